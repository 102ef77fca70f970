"""The control step as the robot runs it: an exported bundle's `Policy.step` through the runtime.

  broncho bench runtime                       # paper-size agent (random init), exported float32 and int8
  broncho bench runtime --bundle b1,b2        # given bundles (e.g. one run exported with each --quantize)

`broncho bench policy` times `policy_step.stream_step` on device-resident frames. This times what the runtime
does each control cycle (`runtime.bundle.Policy.step`): uint8 frame and goal from the host, the deserialized
`jax.export` function with its weights as ~500 arguments, logits and top-k back to numpy. The bundles run
round-robin in chunks (`timing.interleaved_times`, as `bench policy`), so a slow spell of the machine falls on all alike.

JSON: {"bundles": {name: {"step_ms_p50", "step_ms_p99", "quantize", "fusion", "num_parameters",
"weights_mb"}}, "steps", "allocator"}; `name` is the bundle's directory name (float32 / int8 when exported
here).
"""
from __future__ import annotations

import itertools
import os
import tempfile

import numpy as np

from broncho_jax import allocator, timing


def export_paper_bundles(out_dir: str, quantizations: tuple[str, ...] = ("float32", "int8"),
                         variant: str = "paper", fusion: str = "late", seed: int = 0) -> list[str]:
  """One bundle per weight format of a randomly initialised `variant` agent (latency does not depend on
  training); returns their directories."""
  import ml_collections
  from broncho_jax import export
  from broncho_jax.models.gnm import build_policy
  from broncho_jax.models.reactive import reactive_config

  model = build_policy("reactive", variant, seed=seed, fusion=fusion)
  config = ml_collections.ConfigDict({"task": "reactive", "model": reactive_config(variant, fusion=fusion).to_dict()})
  paths = []
  for q in quantizations:
    path = os.path.join(out_dir, q)
    export.export_bundle("", path, model=model, config=config, quantize=q, overwrite=True)
    paths.append(path)
  return paths


def _fresh_frame_steps(b, frames: np.ndarray):
  """A call that runs one control cycle on the next frame, the goal (frames[0]) unchanged. Policy.step
  returns numpy, so the cycle has finished when the call returns."""
  count = itertools.count()
  return lambda: b.policy.step(frames[next(count) % len(frames)], frames[0], False)


def bench_bundles(paths: list[str], steps: int = 100, warmup: int = 5, chunk: int = 10, seed: int = 0) -> dict:
  """{name: figures} of batch-1 `Policy.step` calls, a fresh frame each call and the goal unchanged."""
  from broncho_jax.runtime import bundle as bundle_lib

  loaded = {os.path.basename(os.path.normpath(p)): bundle_lib.load_bundle(p) for p in paths}
  rng = np.random.default_rng(seed)
  calls = {}
  for name, b in loaded.items():
    frames = rng.integers(0, 256, (8,) + b.image_shape, dtype=np.uint8)
    b.policy.reset()
    b.policy.step(frames[0], frames[0], True)
    calls[name] = _fresh_frame_steps(b, frames)
  times = timing.interleaved_times(calls, steps, warmup, chunk)
  out = {}
  for name, b in loaded.items():
    p50, p99 = timing.percentiles_ms(times[name])
    fn = b.manifest["functions"][b.manifest["policy"]]
    out[name] = {"step_ms_p50": round(p50, 3), "step_ms_p99": round(p99, 3),
                 "quantize": b.manifest.get("quantize", "float32"), "fusion": b.manifest.get("fusion"),
                 "num_parameters": int(fn["num_parameters"]),
                 "weights_mb": round(os.path.getsize(os.path.join(b.path, fn["weights"])) / 2**20, 2)}
  return out


def benchmark_runtime(bundles: list[str] | None = None, steps: int = 100, variant: str = "paper") -> dict:
  """The JSON of `broncho bench runtime` (see the module docstring)."""
  if bundles:
    figures = bench_bundles(bundles, steps)
  else:
    with tempfile.TemporaryDirectory(prefix="broncho-bench-runtime-") as tmp:
      figures = bench_bundles(export_paper_bundles(tmp, variant=variant), steps)
  return {"bundles": figures, "steps": steps, "allocator": allocator.current()}
