"""What the trainer does for the hardware it runs on: the depthwise formulation it records, and step profiles.

- `resolve_model_config`: `model.depthwise="auto"` (the default) becomes the formulation built on this backend
  ("shift" on CPU, "grouped" on GPU/TPU: `models.efficientnet.resolve_depthwise`) before the trainer writes
  config.json, so the run directory says what ran, and a model restored from it is built the same way on any
  machine (both formulations hold the same parameters and give the same values).
- `StepProfiler`: `train.profile_steps=[a, b]` records a `jax.profiler` trace of steps a..b-1 (0-based step
  numbers of the whole run, so a resumed run still traces them if it has not passed them) under the work
  directory, in the layout TensorBoard's profile plugin reads: `plugins/profile/<run>/<host>.xplane.pb`, the
  directory TensorBoard already watches for the run's scalars; a `<host>.trace.json.gz` beside it opens in
  Perfetto (ui.perfetto.dev). Compilation falls in the trace if `a` is the first step, so trace a later one.
"""
from __future__ import annotations

import logging
from typing import Any

import jax


def resolve_model_config(config) -> None:
  """Replaces `config.model.depthwise == "auto"` by the formulation this backend builds (in place)."""
  model = config.get("model", None)
  if model is not None and model.get("depthwise", None) == "auto":
    from broncho_jax.models import efficientnet
    model.depthwise = efficientnet.resolve_depthwise("auto")


def profile_window(config) -> tuple[int, int] | None:
  """(a, b) of `config.train.profile_steps`, None when empty or absent."""
  steps = list(config.train.get("profile_steps", []) or [])
  if not steps:
    return None
  if len(steps) != 2 or not 0 <= int(steps[0]) < int(steps[1]):
    raise ValueError(f"train.profile_steps must be [] or [a, b] with 0 <= a < b, got {steps}")
  return int(steps[0]), int(steps[1])


class StepProfiler:
  """Starts a trace before step `a` runs and stops it once step `b - 1` has finished (see the module doc).

  Only process 0 traces: the trace file is named after the host, and the processes of a job on one machine
  (launch/local.sh) would write the same file; on a cluster each host's profile is alike anyway (same program).
  """

  def __init__(self, workdir: str, window: tuple[int, int] | None):
    self.workdir, self.window = workdir, window if jax.process_index() == 0 else None
    self.active = self.done = False

  def at(self, step: int, state: Any) -> None:
    """Call at the top of each loop iteration, before step `step` runs; `state` is the latest state."""
    if self.window is None or self.done:
      return
    a, b = self.window
    if not self.active and a <= step < b:
      jax.block_until_ready(state)   # earlier steps' asynchronous work stays out of the trace
      jax.profiler.start_trace(self.workdir, create_perfetto_trace=True)
      self.active = True
      logging.info("profiling steps %d..%d into %s/plugins/profile", step, b - 1, self.workdir)
    elif self.active and step >= b:
      self.stop(state)

  def stop(self, state: Any) -> None:
    """Ends a trace in progress (after the loop too: the run may end or be pre-empted inside the window)."""
    if self.active:
      jax.block_until_ready(state)   # the traced steps' device work finishes inside the trace
      jax.profiler.stop_trace()
      self.active, self.done = False, True
