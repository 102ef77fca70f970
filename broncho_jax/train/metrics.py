"""Metrics out of a run: JSONL (the record), TensorBoard event files (for looking), a progress bar.

Only process 0 writes. Names follow `train/loss`, `eval/<name>/<metric>`. The JSONL is appended to on
resume, so one file holds a run's whole history, each step once: a run killed after its last checkpoint had
logged steps it will train again, so the writer of the resumed run first drops the rows after the step it
resumed from (and a line the kill cut short).
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from typing import Any

import jax
import numpy as np


def _scalar(v: Any) -> float | int | None:
  try:
    a = np.asarray(v)
  except Exception:  # noqa: BLE001 - non-numeric metrics are skipped, not fatal
    return None
  if a.size != 1:
    return None
  x = a.item()
  if isinstance(x, (bool, np.bool_)):
    return int(x)
  return x if isinstance(x, int) else float(x)


class MetricWriter:
  def __init__(self, workdir: str, tensorboard: bool = True, start_step: int | None = None):
    """`start_step`: the step training (re)starts from; rows logged after it are dropped (see the module)."""
    self.enabled = jax.process_index() == 0
    self.path = os.path.join(workdir, "metrics.jsonl")
    self._tb = None
    if self.enabled:
      os.makedirs(workdir, exist_ok=True)
      if start_step is not None:
        _truncate_after(self.path, int(start_step))
      if tensorboard:
        from tensorboardX import SummaryWriter  # optional: only the writer process needs it
        self._tb = SummaryWriter(os.path.join(workdir, "tb"))

  def write(self, step: int, metrics: dict[str, Any]) -> dict[str, float]:
    clean = {k: s for k, v in metrics.items() if (s := _scalar(v)) is not None}
    if not self.enabled:
      return clean
    with open(self.path, "a") as f:
      f.write(json.dumps({"step": int(step), "time": time.time(), **clean}) + "\n")
    if self._tb is not None:
      for k, v in clean.items():
        if isinstance(v, (int, float)) and math.isfinite(v):
          self._tb.add_scalar(k, v, int(step))
      self._tb.flush()
    return clean

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()


def _read_rows(path: str) -> list[dict]:
  """The rows of a metrics file. A last line that does not parse is a write a kill cut short: skipped with a
  warning. An unparseable line before it is damage, not a kill: an error naming the line."""
  if not os.path.exists(path):
    return []
  with open(path) as f:
    lines = [(i + 1, line) for i, line in enumerate(f) if line.strip()]
  rows = []
  for k, (number, line) in enumerate(lines):
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError as e:
      if k < len(lines) - 1:
        raise ValueError(f"{path}:{number}: not a JSON row ({e})") from None
      logging.warning("%s:%d: skipping a truncated last line (a run killed mid-write): %r", path, number,
                      line[:80])
  return rows


def _truncate_after(path: str, step: int) -> None:
  """Rewrites `path` without the rows logged after `step` (and a cut-short last line), atomically."""
  if not os.path.exists(path):
    return
  rows = _read_rows(path)
  kept = [r for r in rows if int(r.get("step", 0)) <= step]
  with open(path, "rb") as f:
    data = f.read()
  if len(kept) == len(rows) and (not data or data.endswith(b"\n")):
    return   # nothing to drop, and the next row starts on a line of its own
  tmp = f"{path}.tmp"
  with open(tmp, "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in kept)
  os.replace(tmp, path)


def read_metrics(workdir: str) -> list[dict]:
  return _read_rows(os.path.join(workdir, "metrics.jsonl"))


class Progress:
  """A tqdm bar with step rate and ETA; silent off process 0 or when disabled."""

  def __init__(self, total: int, initial: int = 0, desc: str = "train", enabled: bool = True):
    self.bar = None
    if enabled and jax.process_index() == 0:
      from tqdm import tqdm
      self.bar = tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, smoothing=0.1)

  def update(self, n: int = 1, **postfix) -> None:
    if self.bar is not None:
      self.bar.update(n)
      if postfix:
        self.bar.set_postfix({k: f"{v:.4g}" if isinstance(v, float) else v for k, v in postfix.items()},
                             refresh=False)

  def close(self) -> None:
    if self.bar is not None:
      self.bar.close()
