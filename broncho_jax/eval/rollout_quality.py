"""World-model rollouts against the truth, per horizon step and per action, beside two motion-free baselines.

Windows: states of the held-out flights (`decision_set.fly_heldout`), each rolled on in the simulator under
each of the six motion actions held for K steps (the critic's candidates), K+1 real-style frames per window.
Held per action, not the flights' own mixed actions: the critic compares exactly such rollouts, and a split
by action is then clean (a window is "a left" throughout).

Predictions of step k = 1..K, scored by PSNR, SSIM (metrics/ssim.py, scikit-image's) and LPIPS
(metrics/lpips.py, AlexNet; the critic's own score, lower = closer):
  model       -- the DiT's rollout from the VAE latent of the first frame (DDIM or DDPM), decoded by the VAE;
  copy_last   -- the first frame repeated: no motion model at all;
  shift_last  -- the first frame warped as the action would move the camera: a bend is a pure rotation of
                 the camera, whose image motion is exactly the homography K R K^-1 whatever the depth (K the
                 frame intrinsics of constants.py as sim/camera.py scales them, R the bend's rotation as
                 sim/kinematics.py composes it); a translation of s mm along the optical axis zooms the view
                 about the principal point by d / (d - s), exact only for a wall at depth d (ZOOM_DEPTH_MM).
The world model earns its place only where it beats shift_last, which knows the motion but not the airway.
"""
from __future__ import annotations

import functools
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.actions import MOTION_ACTIONS, TRANSLATION_STEP_MM, Action
from broncho_jax.metrics import lpips as lpips_lib
from broncho_jax.metrics.ssim import ssim_batch
from broncho_jax.models.warp_prior import ZOOM_DEPTH_MM, bend_rotation, intrinsics   # shared with the DiT's prior
from broncho_jax.sim import camera as camera_lib, image_ops, kinematics

MOTIONS = np.asarray([int(a) for a in MOTION_ACTIONS], np.int32)
METRICS = ("psnr", "ssim", "lpips")


def source_coordinates(action: int, steps: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
  """(rows, cols) (h, w) in the last frame that each pixel of the view after `steps` x `action` shows."""
  cam = camera_lib.scaled_camera(w, h)
  kmat = intrinsics(w, h)
  yy, xx = np.mgrid[:h, :w].astype(np.float64)
  pix = np.stack([xx + 0.5, yy + 0.5, np.ones_like(xx)], -1)   # pixel centres, as the renderer's rays
  if action in (Action.FORWARD, Action.BACKWARD):
    s = TRANSLATION_STEP_MM * steps * (1.0 if action == Action.FORWARD else -1.0)
    m = ZOOM_DEPTH_MM / max(ZOOM_DEPTH_MM - s, 1e-3)
    src = np.stack([cam.cx + (pix[..., 0] - cam.cx) / m, cam.cy + (pix[..., 1] - cam.cy) / m], -1)
  else:
    # A ray of the new camera, d1 = K^-1 p1, is R d1 in the old camera's frame; it lands at K R d1.
    d = pix @ np.linalg.inv(kmat).T @ bend_rotation(action, steps).T @ kmat.T
    src = d[..., :2] / np.maximum(d[..., 2:], 1e-6)
  return (src[..., 1] - 0.5).astype(np.float32), (src[..., 0] - 0.5).astype(np.float32)


@functools.lru_cache(maxsize=64)
def _coords(action: int, steps: int, h: int, w: int):
  return tuple(jnp.asarray(c) for c in source_coordinates(action, steps, h, w))


def shift_last(last_u8: np.ndarray, action: int, horizon: int) -> np.ndarray:
  """(horizon, H, W, 3) float [0, 1]: the last frame warped as 1..horizon steps of `action` would move it."""
  img = jnp.asarray(last_u8, jnp.float32) / 255.0
  h, w = img.shape[:2]
  return np.stack([np.asarray(image_ops.bilinear(img, *_coords(int(action), k, h, w)))
                   for k in range(1, horizon + 1)])


# ------------------------------------------------------------------------------------------ windows
def action_windows(flown, n_states: int, horizon: int, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
  """(frames (n_states * 6, K+1, H, W, 3) uint8, actions (n_states * 6,)): every motion held K steps from
  n_states valid flown states (drawn seeded, half of them in a decision category where there are enough)."""
  from broncho_jax.eval.decision_set import render_poses
  rec = flown.records
  rng = np.random.default_rng([int(seed), zlib.crc32(b"action_windows") & 0x7FFFFFFF])
  pool = np.argwhere(rec["valid"])
  if len(pool) < n_states:
    raise ValueError(f"only {len(pool)} flown states, need {n_states}")
  idx = pool[rng.choice(len(pool), n_states, replace=False)]
  pos = np.repeat(rec["position"][idx[:, 0], idx[:, 1]], len(MOTIONS), 0)
  rot = np.repeat(rec["rotation"][idx[:, 0], idx[:, 1]], len(MOTIONS), 0)
  actions = np.tile(MOTIONS, n_states)
  p, r = held_poses(flown.env, pos, rot, actions, horizon)
  frames = render_poses(flown.env, p.reshape(-1, 3), r.reshape(-1, 3, 3), seed)
  return frames.reshape(p.shape[:2] + frames.shape[1:]), actions


def held_poses(env, positions_Nx3: np.ndarray, rotations_Nx3x3: np.ndarray, actions: np.ndarray, horizon: int
               ) -> tuple[np.ndarray, np.ndarray]:
  """(positions (N, K+1, 3), rotations (N, K+1, 3, 3)): each start pose, then the env's own kinematics (walls
  included) under its action (N,) held K steps, or its plan (N, K). The bend state starts straight, as a flown
  state's records do not carry it (5 bends of 9 deg stay far inside the [-210, 130] deg range)."""
  actions = np.asarray(actions, np.int32)
  plans = actions if actions.ndim == 2 else np.repeat(actions[:, None], horizon, 1)
  state = jax.vmap(kinematics.initial_state)(jnp.asarray(positions_Nx3), jnp.asarray(rotations_Nx3x3))
  poses_p, poses_r = [np.asarray(positions_Nx3)], [np.asarray(rotations_Nx3x3)]
  for j in range(horizon):   # K kinematic steps of every pose at once (geometry only, cheap)
    state, _ = kinematics.step_scopes(env.scene, state, jnp.asarray(plans[:, j]), env.cfg.scope)
    poses_p.append(np.asarray(state.position))
    poses_r.append(np.asarray(state.rotation))
  return np.stack(poses_p, 1), np.stack(poses_r, 1)


# ------------------------------------------------------------------------------------------ scoring
def frame_scores(lpips_params, pred_BxKxHxWx3, true_BxKxHxWx3) -> dict[str, np.ndarray]:
  """Per window and step PSNR, SSIM, LPIPS, each (B, K); inputs float in [0, 1]."""
  b, k = true_BxKxHxWx3.shape[:2]
  p = jnp.clip(jnp.asarray(pred_BxKxHxWx3, jnp.float32), 0.0, 1.0).reshape((b * k,) + true_BxKxHxWx3.shape[2:])
  t = jnp.asarray(true_BxKxHxWx3, jnp.float32).reshape(p.shape)
  mse = jnp.mean(jnp.square(p - t), axis=(1, 2, 3))
  psnr = 10.0 * jnp.log10(1.0 / jnp.maximum(mse, 1e-10))
  return {"psnr": np.asarray(psnr).reshape(b, k), "ssim": np.asarray(ssim_batch(p, t)).reshape(b, k),
          "lpips": np.asarray(lpips_lib.lpips_distance(lpips_params, p, t)).reshape(b, k)}


def summarize(scores: dict[str, np.ndarray], actions: np.ndarray) -> dict:
  """{psnr, ssim, lpips (means), by_horizon {k: {...}}, by_action {name: {...}}} of (W, K) score arrays."""
  out = {m: float(scores[m].mean()) for m in METRICS}
  k = scores["psnr"].shape[1]
  out["by_horizon"] = {str(j + 1): {m: float(scores[m][:, j].mean()) for m in METRICS} for j in range(k)}
  out["by_action"] = {Action(int(a)).name.lower(): {m: float(scores[m][actions == a].mean()) for m in METRICS}
                      for a in MOTIONS if np.any(actions == a)}
  return out


def baseline_predictions(frames_u8: np.ndarray, actions: np.ndarray, horizon: int) -> dict[str, np.ndarray]:
  """copy_last and shift_last predictions (W, K, H, W, 3) float of windows whose frame 0 is the context."""
  first = frames_u8[:, 0]
  copy = np.repeat(first[:, None].astype(np.float32) / 255.0, horizon, axis=1)
  shift = np.stack([shift_last(f, int(a), horizon) for f, a in zip(first, actions)])
  return {"copy_last": copy, "shift_last": shift}


def picture_grid(frames_u8: np.ndarray, preds: dict[str, np.ndarray], actions: np.ndarray, path: str) -> str:
  """A png: for the first window of each action, rows true / model / shift_last over steps 0..K."""
  from PIL import Image
  rows = []
  for a in MOTIONS:
    j = np.flatnonzero(actions == a)
    if not len(j):
      continue
    j = int(j[0])
    true = frames_u8[j]
    rows.append(np.concatenate(list(true), axis=1))
    for name in ("model", "shift_last"):
      if name in preds:
        pred = (np.clip(preds[name][j], 0, 1) * 255).round().astype(np.uint8)
        rows.append(np.concatenate([true[0]] + list(pred), axis=1))
    rows.append(np.zeros((4, rows[-1].shape[1], 3), np.uint8))   # a gap between actions
  grid = np.concatenate(rows, axis=0)
  Image.fromarray(grid).resize((grid.shape[1] * 2, grid.shape[0] * 2), Image.NEAREST).save(path)
  return path
