"""The shift-last warp as the world model's prior: what the camera motion alone does to the last frame.

A bend is a pure rotation of the camera, whose image motion is exactly the homography K R K^-1 whatever the
depth; a translation of s mm along the optical axis zooms the view about the principal point by d / (d - s),
exact only for a wall at depth d (ZOOM_DEPTH_MM). eval/rollout_quality.py's `shift_last` baseline applies it to
a frame for one action held k steps (closed form); here the same per-step homographies are composed for any
action sequence (a window's executed actions are mixed), the zoom depth moving with each translation, so a
held action gives the same warp (tests/models/test_warp_prior.py checks it against `shift_last`).

Applied to VAE latents (`warp_latents`), not pixels: the training windows are cached latents, and a conv
encoder is close to equivariant under these small motions, so the warped latent of the last context frame
is a cheap prior available both in the train step and in the critic's rollout. `models/dit.py` (config
`warp_prior`) predicts each future frame as that warp plus a learned correction, so an untrained model rolls
out the warp itself and training only has to learn what the geometry misses.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.actions import BEND_STEP_DEG, NUM_ACTIONS, TRANSLATION_STEP_MM, Action
from broncho_jax.constants import FRAME_HEIGHT, FRAME_WIDTH
from broncho_jax.models import diffusion
from broncho_jax.sim import camera as camera_lib, image_ops

# A typical distance to the wall in view along the scope's axis: lumens of 3-9 mm diameter seen at grazing
# angles put most of the frame at 10-20 mm.
ZOOM_DEPTH_MM = 15.0


def bend_rotation(action: int, steps: int) -> np.ndarray:
  """new-camera-in-old-camera rotation after `steps` bends (sim/kinematics.py: RIGHT + about camera y, UP +
  about camera x, composed on the right of world_from_camera)."""
  a = np.deg2rad(BEND_STEP_DEG * steps * (1.0 if action in (Action.RIGHT, Action.UP) else -1.0))
  c, s = np.cos(a), np.sin(a)
  if action in (Action.LEFT, Action.RIGHT):
    return np.asarray([[c, 0, s], [0, 1, 0], [-s, 0, c]])
  return np.asarray([[1, 0, 0], [0, c, -s], [0, s, c]])


def intrinsics(width: int = FRAME_WIDTH, height: int = FRAME_HEIGHT) -> np.ndarray:
  cam = camera_lib.scaled_camera(width, height)
  return np.asarray([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])


@functools.lru_cache(maxsize=None)
def _rotation_table(width: int, height: int) -> np.ndarray:
  """(NUM_ACTIONS + 1, 3, 3): one step's source homography K R K^-1 per action id; identity for translations
  (their zoom depends on the depth, applied apart), SWITCH and the DiT's NO_ACTION."""
  kmat = intrinsics(width, height)
  table = np.tile(np.eye(3), (NUM_ACTIONS + 1, 1, 1))
  for a in (Action.LEFT, Action.RIGHT, Action.UP, Action.DOWN):
    table[int(a)] = kmat @ bend_rotation(int(a), 1) @ np.linalg.inv(kmat)
  return table.astype(np.float32)


def window_homographies(actions_BxK: jax.Array, width: int = FRAME_WIDTH, height: int = FRAME_HEIGHT
                        ) -> jax.Array:
  """(B, K, 3, 3): for future frame k, the homography taking its pixel (continuous coordinates, pixel centres
  at +0.5) to where that point is in the window's first frame, after actions 1..k."""
  actions_BxK = jnp.asarray(actions_BxK, jnp.int32)
  b, k = actions_BxK.shape
  cam = camera_lib.scaled_camera(width, height)
  rot = jnp.asarray(_rotation_table(width, height))
  h = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (b, 3, 3))
  depth = jnp.full((b,), ZOOM_DEPTH_MM, jnp.float32)
  out = []
  for j in range(k):   # K is small and static: unrolled
    a = actions_BxK[:, j]
    s = jnp.where(a == int(Action.FORWARD), TRANSLATION_STEP_MM, jnp.where(a == int(Action.BACKWARD),
                                                                           -TRANSLATION_STEP_MM, 0.0))
    inv_m = jnp.maximum(depth - s, 1e-3) / depth   # 1 / zoom; 1 for every other action
    zero, one = jnp.zeros_like(inv_m), jnp.ones_like(inv_m)
    zoom = jnp.stack([jnp.stack([inv_m, zero, cam.cx * (1 - inv_m)], -1),
                      jnp.stack([zero, inv_m, cam.cy * (1 - inv_m)], -1),
                      jnp.stack([zero, zero, one], -1)], -2)
    h = h @ rot[a] @ zoom   # new pixel -> previous frame's pixel -> ... -> first frame's pixel
    depth = jnp.maximum(depth - s, 1e-3)
    out.append(h)
  return jnp.stack(out, 1)


def warp_latents(z_BxHxWxC: jax.Array, actions_BxK: jax.Array, stride: float) -> jax.Array:
  """(B, K, H, W, C): each frame (latent grid of `stride` pixels per cell, or an image at stride 1) warped as
  actions 1..k of its window move the camera, sampled bilinearly with the border clamped (rollout_quality's
  shift_last on images)."""
  b, hh, ww, c = z_BxHxWxC.shape
  homs = window_homographies(actions_BxK)                       # (B, K, 3, 3)
  yy, xx = jnp.meshgrid(jnp.arange(hh, dtype=jnp.float32), jnp.arange(ww, dtype=jnp.float32), indexing="ij")
  pix = jnp.stack([(xx + 0.5) * stride, (yy + 0.5) * stride, jnp.ones_like(xx)], -1)   # cell centres in pixels
  src = jnp.einsum("bkij,hwj->bkhwi", homs, pix)
  src = src[..., :2] / jnp.maximum(src[..., 2:], 1e-6)
  rows, cols = src[..., 1] / stride - 0.5, src[..., 0] / stride - 0.5
  per_frame = jax.vmap(image_ops.bilinear, in_axes=(None, 0, 0))            # over K
  return jax.vmap(per_frame)(z_BxHxWxC, rows, cols).astype(z_BxHxWxC.dtype)


def eps_from_residual(x_BxFx: jax.Array, t_BxF: jax.Array, residual_BxFx: jax.Array, prior_BxKx: jax.Array,
                      schedule: tuple[int, float, float]) -> jax.Array:
  """The noise a sampler expects when the network's output on the K future frames is a correction to the
  prior's clean latent: x0 = prior + residual, eps = (x_t - sqrt(abar) x0) / sqrt(1 - abar). A zero residual
  (an untrained adaLN-Zero DiT) makes every DDIM step, and DDPM's last, land on the prior exactly. The context
  frames keep the network's output (no loss or sampler reads it)."""
  k = prior_BxKx.shape[1]
  abar = diffusion.linear_schedule(*schedule).alphas_cumprod[t_BxF[:, -k:]]   # traced once, a constant
  abar = abar.reshape(abar.shape + (1,) * (x_BxFx.ndim - 2))
  x0 = prior_BxKx + residual_BxFx[:, -k:]
  eps = (x_BxFx[:, -k:] - jnp.sqrt(abar) * x0) / jnp.sqrt(1.0 - abar)
  return jnp.concatenate([residual_BxFx[:, :-k], eps.astype(residual_BxFx.dtype)], axis=1)
