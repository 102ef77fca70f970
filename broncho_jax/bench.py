"""`broncho bench data`: the input pipeline's rate against the demo builder's and the reactive trainer's.

- pipeline_examples_per_s / workers: `data_pipeline.bench` (decode + augment + batch, 0 and >0 workers);
- write_examples_per_s: TFDS encoding + writing of ready-made episodes alone;
- build_examples_per_s: the simulator demonstrations builder (plan, fly, render, encode, write), timed on a
  second build in the same process so XLA compilation is not counted;
- trainer_examples_per_s: the shared trainer's jitted step on the `small` reactive agent at batch 32 (the
  CPU configuration, the hungriest consumer here); headroom = pipeline / trainer (target >= 5).
"""
from __future__ import annotations

import tempfile
import time



def builder_rate(scale: float = 0.01) -> float:
  from data_pipeline import build
  with tempfile.TemporaryDirectory() as tmp:
    build.build("demos_phantom", scale, tmp, seed=1, progress=False)   # warm-up: compiles rollout + renderer
    t0 = time.perf_counter()
    res = build.build("demos_phantom", scale, tmp, seed=2, progress=False)
    return res["instances"] / (time.perf_counter() - t0)


def trainer_rate(variant: str = "small", batch: int = 32) -> float:
  from broncho_jax.models import bench_policy
  return bench_policy.bench_train(variant, batch)


def data_benchmark() -> dict:
  from data_pipeline import bench as data_bench
  out = data_bench.run_data_benchmark()
  out["write_examples_per_s"] = out.pop("build_examples_per_s")  # TFDS encode + write of ready episodes only
  out["build_examples_per_s"] = builder_rate()
  out["trainer_examples_per_s"] = trainer_rate()
  out["headroom"] = out["pipeline_examples_per_s"] / out["trainer_examples_per_s"]
  return out
