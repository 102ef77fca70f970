"""The recorder: every runtime session is an episode in the dataset's recorded format.

Steps go through `broncho_jax.formats.recorded.EpisodeWriter` (docs/recorded_format.md), so a session --
autonomous or teleoperated -- is training data as it stands: `broncho data build --dataset user
--source ROOT` reads it with no conversion. What the dataset schema has no field for goes next to it in
`runtime.jsonl` (one JSON object per line, ignored by the dataset reader):
  {"type": "step", "t": 3, "source": "reactive", "logits": [...], "topk": [...], "timings_ms": {...}, ...}
  {"type": "hold", "reason": "blank", "detail": "...", "time_s": 1.2}       frames held, never acted on
  {"type": "refused", "action": "left", "reason": "...", ...}               safety or device refusals
  {"type": "stop", "reason": "..."}                                         why the session ended
and the run summary lands in `episode.json`'s `extra.summary` when the episode is closed; a session that
an error cut short is closed all the same, with the reason in `extra.aborted`.
A session that ended before its first executed step has no step to record: its directory keeps only
`runtime.jsonl` and stays incomplete (no episode.json), which the dataset reader refuses or skips.
"""
from __future__ import annotations

import json
import os
import time
from typing import Any

import numpy as np

from broncho_jax import actions as A
from broncho_jax.formats import recorded

RUNTIME_LOG = "runtime.jsonl"


def _jsonable(x: Any) -> Any:
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.ndarray):
    return x.tolist()
  if isinstance(x, (np.floating, float)):
    return round(float(x), 6)
  if isinstance(x, (np.integer, np.bool_)):
    return x.item()
  if isinstance(x, A.Action):
    return x.name.lower()
  if x is None or isinstance(x, (str, int, bool)):
    return x
  return str(x)


def episode_name(target: str = "", root: str = ".") -> str:
  """A unique, sortable directory name: <UTC time>-<target>[-n]."""
  base = time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + (f"-{target}" if target else "")
  name, n = base, 1
  while os.path.exists(os.path.join(root, name)):
    n += 1
    name = f"{base}-{n}"
  return name


class Recorder:
  def __init__(self, root: str, name: str | None = None, *, domain: str, tree_id: str = "", target: str = "",
               source: str = "runtime", extra: dict | None = None):
    os.makedirs(root, exist_ok=True)
    name = name or episode_name(target, root)
    self.writer = recorded.EpisodeWriter(root, name, domain=domain, tree_id=tree_id, target=target,
                                         source=source, extra=_jsonable(extra or {}))
    self.path = self.writer.path
    self._log = open(os.path.join(self.path, RUNTIME_LOG), "w")

  @property
  def num_steps(self) -> int:
    return self.writer.num_steps

  def _write(self, entry: dict) -> None:
    self._log.write(json.dumps(_jsonable(entry)) + "\n")
    self._log.flush()

  def step(self, frame, goal, action, *, source: str, executed_action=None, acceptable=None, pose=None,
           subgoal_index: int = 0, generation: int = -1, contact: bool = False, time_s: float | None = None,
           timings_ms: dict | None = None, logits=None, topk=None, info: dict | None = None) -> int:
    """One executed step: the frame that was acted on, its goal, the action, and how it was decided."""
    t = self.writer.add_step(frame, goal, action, executed_action=executed_action, acceptable=acceptable,
                             pose=pose, subgoal_index=subgoal_index, generation=generation, contact=contact,
                             time_s=time_s)
    self._write({"type": "step", "t": t, "action": A.parse_action(action), "source": source, "time_s": time_s,
                 "logits": logits, "topk": topk, "timings_ms": timings_ms or {}, "info": info or {}})
    return t

  def event(self, kind: str, **fields) -> None:
    self._write({"type": kind, **fields})

  def close(self, summary: dict | None = None, aborted: str | None = None) -> str | None:
    """Completes the episode; returns its directory, or None when no step was recorded (left incomplete).

    `aborted`: why the session was cut short by an error; kept in `extra.aborted`, so the steps that were
    executed stay readable while the dataset's builder can tell the episode ended abnormally."""
    if self._log.closed:
      return self.path if self.writer.num_steps else None
    if summary is not None:
      self.event("summary", **summary)
    if aborted is not None:
      self.writer.meta["extra"] = {**self.writer.meta.get("extra", {}), "aborted": str(aborted)}
    self._log.close()
    if self.writer.num_steps == 0:
      # No step: nothing the dataset could read. Leaving the writer as an exception would (documented in
      # recorded.py) keeps the directory incomplete; the log stays there for diagnosis.
      self.writer.__exit__(RuntimeError, None, None)
      return None
    if summary is not None:
      self.writer.meta["extra"] = {**self.writer.meta.get("extra", {}), "summary": _jsonable(summary)}
    return self.writer.close()
