"""`broncho bench render`: the renderer's frames/s at the model's frame size, single and vmapped batches."""
from __future__ import annotations

import time

import jax
import numpy as np

from broncho_jax.sim import appearance as appearance_lib
from broncho_jax.sim import expert_flights, render
from broncho_jax.sim.reports import flight_poses


def render_benchmark(batch: int = 64, repeats: int = 5, seed: int = 0, cfg=render.RenderConfig()) -> dict:
  """Frames/s at 85x64 along expert flights: one pose per call, and `batch` poses per vmapped call."""
  flights = expert_flights.fly_expert(targets=("RB1", "LB10"))
  positions, rotations, _ = flight_poses(flights, every=1)
  app_real = appearance_lib.appearance_for_domain("phantom", seed)
  app_virtual = appearance_lib.virtual_appearance()

  def fps(n: int, style: str) -> float:
    params = app_real if style == "real" else app_virtual
    idx = np.arange(n) % len(positions)
    keys = jax.random.split(jax.random.key(seed), n)
    call = lambda i: render.render_frames(flights.scene, positions[(idx + i) % len(positions)],  # noqa: E731
                                          rotations[(idx + i) % len(positions)], params, keys, cfg=cfg,
                                          style=style)
    jax.block_until_ready(call(0))  # compile
    best = np.inf
    for r in range(repeats):
      t0 = time.perf_counter()
      jax.block_until_ready(call(r + 1))
      best = min(best, time.perf_counter() - t0)
    return n / best

  return {
      "fps_single_real": fps(1, "real"),
      "fps_batched_real": fps(batch, "real"),
      "fps_batched_virtual": fps(batch, "virtual"),
      "height": cfg.height, "width": cfg.width, "batch": batch,
      "num_nearest": cfg.num_nearest, "devices": [str(d) for d in jax.devices()],
  }
