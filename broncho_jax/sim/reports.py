"""The simulator's figures for the record: oracle closed loop and lens-contamination SSIM (the renderer's speed
is `broncho bench render`, broncho_jax/bench/render.py).

Each function returns a JSON-ready dict whose keys are stable (the CLI prints them; issues quote them).
"""
from __future__ import annotations

import jax
import numpy as np

from broncho_jax.sim import appearance as appearance_lib
from broncho_jax.sim import artifacts, env as env_lib, expert_flights, render
from broncho_jax.metrics.ssim import ssim_batch


def oracle_report(cfg: env_lib.EnvConfig = env_lib.EnvConfig()) -> dict:
  """The expert, closed loop, toward the 17 default phantom targets."""
  flights = expert_flights.fly_expert(cfg=cfg)
  return flights.summary(cfg)


def flight_poses(flights: expert_flights.FlightSet, every: int = 4):
  """(positions (N,3), rotations (N,3,3), trajectory index (N,)) sampled every `every` valid steps."""
  pos, rot, traj = [], [], []
  for i in range(len(flights.plans)):
    valid = np.flatnonzero(flights.records["valid"][i])[::every]
    pos.append(flights.records["position"][i][valid])
    rot.append(flights.records["rotation"][i][valid])
    traj.append(np.full(len(valid), i))
  return np.concatenate(pos), np.concatenate(rot), np.concatenate(traj)


def render_real(scene, positions, rotations, appearance, seed: int = 0, cfg=render.RenderConfig(), chunk=256):
  """Real-style frames (N, H, W, 3) float32 for many poses, rendered in fixed-size chunks (one compile)."""
  out = []
  n = len(positions)
  for start in range(0, n, chunk):
    idx = np.arange(start, start + chunk) % n  # pad the last chunk by wrapping; trimmed below
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), start), chunk)
    img, _ = render.render_frames(scene, positions[idx], rotations[idx], appearance, keys, cfg=cfg, style="real")
    out.append(np.asarray(img)[: min(chunk, n - start)])
  return np.concatenate(out)


def contamination_ssim(every: int = 4, seed: int = 0, params: artifacts.LensParams | None = None,
                       flights: expert_flights.FlightSet | None = None) -> dict:
  """Mean SSIM between clean and lens-contaminated views of the same poses along the expert flights.

  The lens film is drawn once per trajectory (it sits on the lens, not in the scene), as in the paper's
  contaminated-lens trials.
  """
  flights = expert_flights.fly_expert() if flights is None else flights
  positions, rotations, traj = flight_poses(flights, every)
  appearance = appearance_lib.appearance_for_domain("phantom", seed)
  clean = render_real(flights.scene, positions, rotations, appearance, seed)
  lens_keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), 991), len(flights.plans))[traj]
  params = artifacts.LensParams() if params is None else params
  dirty = np.asarray(jax.jit(jax.vmap(artifacts.lens_contamination, in_axes=(0, 0, None)))(clean, lens_keys, params))
  scores = np.asarray(ssim_batch(clean, dirty))
  return {"ssim_mean": float(scores.mean()), "ssim_std": float(scores.std()), "n": int(len(scores)),
          "strength": float(params.strength)}
