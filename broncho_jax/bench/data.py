"""`broncho bench data`: the input pipeline's rate against the demo builder's and the reactive trainer's.

- pipeline_examples_per_s / workers: the training pipeline (decode + augment + batch, 0 and >0 workers) on a
  dataset of synthetic airway-like episodes built in a temporary directory (their frames look like an airway
  view, a dark lumen drifting over smooth, mildly noisy mucosa, so PNG sizes and decode costs are near those
  of rendered frames; pure noise would compress ~4x worse and understate the rate);
- write_examples_per_s: TFDS encoding + writing of ready-made episodes alone;
- build_examples_per_s: the simulator demonstrations builder (plan, fly, render, encode, write), timed on a
  second build in the same process so XLA compilation is not counted;
- trainer_examples_per_s: the shared trainer's jitted step on the `small` reactive agent at batch 32 (the
  CPU configuration, the hungriest consumer here); headroom = pipeline / trainer (target >= 5).

Spawned workers re-import the main module: call this under an `if __name__ == "__main__":` guard (the
`broncho` console script has one).
"""
from __future__ import annotations

import logging
import tempfile
import time
from typing import Any, Iterator

import cv2
import numpy as np

from broncho_jax.actions import NUM_ACTIONS
from broncho_jax.constants import FRAME_HEIGHT, FRAME_WIDTH
from broncho_jax.formats.episode import make_episode
from data_pipeline import pipeline, tfds_io


class BenchSteps(tfds_io.StepDatasetBuilder):
  """Synthetic airway-like episodes for the data pipeline benchmark."""


def _frame(rng: np.random.Generator, centre: np.ndarray, radius: float, clean: bool) -> np.ndarray:
  yy, xx = np.mgrid[0:FRAME_HEIGHT, 0:FRAME_WIDTH].astype(np.float32)
  r2 = ((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / radius**2
  shade = 0.25 + 0.75 * (1.0 - np.exp(-r2))  # dark lumen, bright wall
  tint = np.asarray([0.85, 0.45, 0.40], np.float32)
  if not clean:  # "real" style: low-frequency mucosa texture and sensor noise
    texture = cv2.resize(rng.uniform(0.8, 1.2, (6, 8)).astype(np.float32), (FRAME_WIDTH, FRAME_HEIGHT),
                         interpolation=cv2.INTER_CUBIC)
    shade = shade * texture
  img = shade[..., None] * tint * 255.0
  if not clean:
    img = img + rng.normal(0.0, 3.0, img.shape)
  return np.clip(img, 0, 255).astype(np.uint8)


def synthetic_episodes(num_episodes: int, length: int, seed: int = 0,
                       domain: str = "phantom") -> Iterator[dict[str, Any]]:
  """Schema-valid numpy episodes (`formats.episode.EPISODE_STEP_FIELDS`) with airway-like frames."""
  rng = np.random.default_rng(seed)
  for e in range(num_episodes):
    start = rng.uniform([20, 15], [65, 49])
    drift = rng.normal(0.0, 1.0, (length, 2)).cumsum(0)
    centres = np.clip(start + drift, [5, 5], [FRAME_WIDTH - 5, FRAME_HEIGHT - 5])
    radius = rng.uniform(8, 16)
    image = np.stack([_frame(rng, c, radius, clean=False) for c in centres])
    goal = np.stack([_frame(rng, c + 2.0, radius, clean=True) for c in centres])
    yield make_episode(image, goal, rng.integers(0, NUM_ACTIONS, length), generation=np.arange(length) // 5,
                       subgoal_index=np.arange(length) // 5, domain=domain, tree_id=f"bench{seed}",
                       trajectory_id=f"bench{seed}-{e}", source="bench")


def _examples_per_s(config, warmup: int, batches: int) -> float:
  it = iter(pipeline.make_pipeline(config))
  try:
    for _ in range(warmup):
      next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
      next(it)
    return batches * config.batch_size / (time.perf_counter() - t0)
  finally:
    it.close()  # stops spawned workers (and frees their shared memory) before the next setting runs


def run_data_benchmark(num_episodes: int = 24, episode_length: int = 40, batch_size: int = 32,
                       batches: int = 40, warmup: int = 3, workers: int = 2, history: int = 1,
                       workdir: str | None = None) -> dict[str, float | int]:
  """{"pipeline_examples_per_s", "workers", "build_examples_per_s"} measured on this machine.

  `pipeline_examples_per_s` is the faster of 0 and `workers` worker processes; `workers` says which.
  """
  # Generated before the clock starts: the builder's rate is encoding + writing, not our fake renderer.
  episodes = list(synthetic_episodes(num_episodes, episode_length, seed=0))
  second = list(synthetic_episodes(max(num_episodes // 4, 2), episode_length, seed=1, domain="exvivo"))
  with tempfile.TemporaryDirectory(dir=workdir) as tmp:
    t0 = time.perf_counter()
    main = tfds_io.build_step_dataset(
        BenchSteps, tfds_io.StepBuilderConfig(name="main", episodes_fn=lambda: iter(episodes)), tmp)
    build_s = time.perf_counter() - t0
    extra = tfds_io.build_step_dataset(
        BenchSteps, tfds_io.StepBuilderConfig(name="extra", episodes_fn=lambda: iter(second)), tmp)

    cfg = pipeline.default_config()
    cfg.mixture = [{"name": "phantom_manual", "path": main.data_dir, "weight": 0.8},
                   {"name": "exvivo", "path": extra.data_dir, "weight": 0.2}]
    cfg.batch_size, cfg.history, cfg.shard_index, cfg.shard_count = batch_size, history, 0, 1
    rates = {}
    for w in sorted({0, workers}):
      cfg.workers = w
      rates[w] = _examples_per_s(cfg, warmup, batches)
  best = max(rates, key=rates.get)
  logging.info("data pipeline examples/s by worker count: %s", {w: round(r, 1) for w, r in rates.items()})
  return {"pipeline_examples_per_s": float(rates[best]), "workers": int(best),
          "build_examples_per_s": float(num_episodes * episode_length / build_s)}


def builder_rate(scale: float = 0.01) -> float:
  from data_pipeline import build
  with tempfile.TemporaryDirectory() as tmp:
    build.build("demos_phantom", scale, tmp, seed=1, progress=False)   # warm-up: compiles rollout + renderer
    t0 = time.perf_counter()
    res = build.build("demos_phantom", scale, tmp, seed=2, progress=False)
    return res["instances"] / (time.perf_counter() - t0)


def trainer_rate(variant: str = "small", batch: int = 32) -> float:
  from broncho_jax.bench import policy as bench_policy
  return bench_policy.bench_train(variant, batch)


def data_benchmark() -> dict:
  out = run_data_benchmark()
  out["write_examples_per_s"] = out.pop("build_examples_per_s")  # TFDS encode + write of ready episodes only
  out["build_examples_per_s"] = builder_rate()
  out["trainer_examples_per_s"] = trainer_rate()
  out["headroom"] = out["pipeline_examples_per_s"] / out["trainer_examples_per_s"]
  return out
