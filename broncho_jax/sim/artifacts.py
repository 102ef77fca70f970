"""Image-space artifacts of real bronchoscopy: lens contamination, mucus, bubbles, motion blur, noise, blood.

Each artifact is a seeded pure function `(image_HxWx3 float32 in [0, 1], key, params) -> image`, jitted and
vmappable over images and keys. Params are frozen dataclasses registered as pytrees: float fields are data
(traceable, so a strength can be bisected or vmapped without recompiling), counts and flags are static
(they fix shapes or which code runs). Lengths are pixels of a 64-row image and scale with min(H, W).

`apply_artifacts` applies them in (nearly) physical order: the scene's motion blur, blood, mucus and bubbles,
then the contamination on the lens (so it is not motion-blurred), then the sensor's noise.
Pass the episode's key as `lens_key` to keep one film on the lens for all frames of an episode.

The lens model and its calibration live in `lens.py` and are re-exported here.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.sim.image_ops import bilinear, draws, field_cells, fold, grid, hash_u32, prep, pytree, scale
from broncho_jax.sim.image_ops import bump, materialize, screen, smooth_field, smoothstep, static, to_unit
from broncho_jax.sim.lens import LensParams, calibrate_lens_strength, lens_contamination, lens_film_mask
from broncho_jax.sim.lens import mean_lens_ssim

__all__ = [
    "ArtifactConfig", "BloodParams", "BubbleParams", "LensParams", "MotionBlurParams", "MucusParams", "NoiseParams",
    "apply_artifacts", "blood_tint", "bubbles", "calibrate_lens_strength", "lens_contamination", "lens_film_mask",
    "mean_lens_ssim", "motion_blur", "motion_for_action", "mucus", "sensor_noise",
]


# ------------------------------------------------------------------------------------------ mucus and bubbles


@pytree
class MucusParams:
  """Whitish, shiny, translucent blobs: soft-edged ellipses, thicker at the centre, with a specular spot."""
  strength: float = 1.0
  size_min: float = 0.06        # semi-major axis, fraction of min(H, W)
  size_max: float = 0.22
  aspect_max: float = 2.5
  opacity: float = 0.6
  color: tuple[float, float, float] = (0.93, 0.90, 0.82)
  edge: float = 0.25            # edge softness, fraction of the radius
  highlight: float = 0.8
  count: int = static(3)


@jax.jit
def mucus(image: jax.Array, key: jax.Array, params: MucusParams = MucusParams()) -> jax.Array:
  img = prep(image)
  h, w = img.shape[:2]
  p, n = params, params.count
  s = jnp.clip(p.strength, 0.0, 1.0)
  (u,) = draws(key, "mucus", (5, n))
  cy, cx = (0.1 + 0.8 * u[0]) * h, (0.1 + 0.8 * u[1]) * w
  a = (p.size_min + (p.size_max - p.size_min) * u[2]) * min(h, w)
  b = a / (1.0 + (jnp.maximum(p.aspect_max, 1.0) - 1.0) * u[3])
  ca, sa = jnp.cos(jnp.pi * u[4]), jnp.sin(jnp.pi * u[4])
  yy, xx = grid(h, w)
  # Mucus reflects the headlight, so it is bright where the wall behind is lit, not a flat grey. Shading
  # from the clean scene (not the running composite) keeps each blob's cost independent of the others.
  shade = jnp.asarray(p.color, jnp.float32) * (0.55 + 0.45 * jnp.mean(img, axis=-1, keepdims=True))
  for i in range(n):
    du = (xx - cx[i]) * ca[i] + (yy - cy[i]) * sa[i]
    dv = (yy - cy[i]) * ca[i] - (xx - cx[i]) * sa[i]
    rho2 = (du / a[i]) ** 2 + (dv / b[i]) ** 2
    edge = smoothstep(0.5 + (1.0 - jnp.sqrt(rho2)) / (4.0 * p.edge))
    alpha = p.opacity * s * edge * (1.0 - 0.3 * jnp.minimum(rho2, 1.0))
    img = img + alpha[..., None] * (shade - img)
    # The wet dome mirrors the headlight just off its centre (light and camera sit together).
    spot = bump(((du + 0.3 * a[i]) ** 2 + (dv + 0.3 * b[i]) ** 2) / (0.75 * b[i]) ** 2)
    img = screen(img, (p.highlight * s * spot)[..., None])
  return jnp.clip(img, 0.0, 1.0)


@pytree
class BubbleParams:
  """Bubbles: bright rim, small highlight, darker inside. One big, nearly opaque bubble can be put over a
  given image point (`center_xy`) to occlude, e.g., the target lumen."""
  strength: float = 1.0
  radius_min: float = 0.03      # fraction of min(H, W)
  radius_max: float = 0.09
  rim: float = 0.75
  rim_width: float = 0.15       # fraction of the radius
  darken: float = 0.3
  highlight: float = 0.9
  big_radius: float = 0.3       # the occluding bubble, fraction of min(H, W)
  big_opacity: float = 0.85     # its membrane hides what is behind
  count: int = static(4)


def _one_bubble(img, tint, yy, xx, cy, cx, r, opacity, p: BubbleParams, s):
  rho = jnp.sqrt((yy - cy) ** 2 + (xx - cx) ** 2) / r
  inside = smoothstep(0.5 + (1.0 - rho) / 0.16)[..., None]
  # The membrane mirrors the lit scene, more towards the top: a gradient, so it reads as a sphere.
  film = tint * (0.85 - 0.25 * ((yy - cy) / r))[..., None]
  inner = img * (1.0 - p.darken * s)
  img = img + inside * (inner + opacity * s * (film - inner) - img)
  ring = bump(((rho - 1.0 + 0.5 * p.rim_width) / p.rim_width) ** 2)
  spot = bump(((yy - cy + 0.4 * r) ** 2 + (xx - cx + 0.4 * r) ** 2) / (0.36 * r) ** 2)
  return screen(img, (s * (p.rim * ring + p.highlight * spot))[..., None])


@jax.jit
def bubbles(image: jax.Array, key: jax.Array, params: BubbleParams = BubbleParams(),
            center_xy: jax.Array | None = None) -> jax.Array:
  """Small bubbles at random, plus one big bubble centred on `center_xy` if given (pixel coordinates as
  `Camera.project` gives them: x right, y down, pixel (i, j) centred at (j + 0.5, i + 0.5))."""
  img = prep(image)
  h, w = img.shape[:2]
  p, n = params, params.count
  s = jnp.clip(p.strength, 0.0, 1.0)
  (u,) = draws(key, "bubbles", (3, n))
  cy, cx = (0.05 + 0.9 * u[0]) * h, (0.05 + 0.9 * u[1]) * w
  r = (p.radius_min + (p.radius_max - p.radius_min) * u[2]) * min(h, w)
  mean = jnp.mean(img, axis=(0, 1))
  tint = 0.5 * mean / jnp.maximum(jnp.max(mean), 1e-3) + 0.45
  yy, xx = grid(h, w)
  for i in range(n):
    img = _one_bubble(img, tint, yy, xx, cy[i], cx[i], r[i], 0.0, p, s)
  if center_xy is not None:
    c = jnp.asarray(center_xy, jnp.float32) - 0.5
    img = _one_bubble(img, tint, yy, xx, c[1], c[0], p.big_radius * min(h, w), p.big_opacity, p, s)
  return jnp.clip(img, 0.0, 1.0)


# ------------------------------------------------------------------------------------------ motion, sensor, blood


@pytree
class MotionBlurParams:
  """The scene moving during the exposure: a line of `length_px` at `angle_deg` (0 = +x right, 90 = +y
  down) plus a radial `zoom` (share of the distance to the image centre swept: forward/backward)."""
  length_px: float = 4.0
  angle_deg: float = 0.0
  zoom: float = 0.0
  taps: int = static(5)


def motion_for_action(action: jax.Array, length_px: float = 4.0, zoom: float = 0.08) -> MotionBlurParams:
  """Motion blur as the last action would cause it (traceable in `action`, so it vmaps over steps):
  translations zoom, left/right bends sweep horizontally, up/down vertically, switch does not move."""
  a = jnp.asarray(action, jnp.int32)
  length = jnp.asarray([0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0], jnp.float32)[a] * length_px
  angle = jnp.asarray([0.0, 0.0, 0.0, 0.0, 90.0, 90.0, 0.0], jnp.float32)[a]
  radial = jnp.asarray([1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0], jnp.float32)[a] * zoom
  return MotionBlurParams(length_px=length, angle_deg=angle, zoom=radial)


@jax.jit
def motion_blur(image: jax.Array, key: jax.Array, params: MotionBlurParams = MotionBlurParams()) -> jax.Array:
  """Directional + radial blur. `key` is unused (the motion sets the blur); kept for one artifact API."""
  del key
  img = prep(image)
  h, w = img.shape[:2]
  yy, xx = grid(h, w)
  length, ang = params.length_px * scale(h, w), jnp.deg2rad(params.angle_deg)
  cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
  acc = 0.0
  for t in np.linspace(-0.5, 0.5, params.taps):
    zoom = 1.0 + t * params.zoom
    acc = acc + bilinear(img, cy + (yy - cy) * zoom + t * length * jnp.sin(ang),
                         cx + (xx - cx) * zoom + t * length * jnp.cos(ang))
  return jnp.clip(acc / params.taps, 0.0, 1.0)


@pytree
class NoiseParams:
  read_sigma: float = 0.01      # signal-independent read noise
  shot_sigma: float = 0.02      # photon noise, grows with sqrt(signal)


@jax.jit
def sensor_noise(image: jax.Array, key: jax.Array, params: NoiseParams = NoiseParams()) -> jax.Array:
  img = prep(image)
  sigma = params.read_sigma + params.shot_sigma * jnp.sqrt(img)
  # Per-pixel noise from an integer hash of (pixel, seed) rather than threefry over the whole frame: the same
  # statistics for a sensor model, a fraction of the run time, and ~1.5 s less compile.
  seed = jax.random.bits(fold(key, "noise"), (2,), jnp.uint32)
  idx = jnp.arange(img.size, dtype=jnp.uint32).reshape(img.shape)
  # Two hash stages keyed differently, so frames with nearby seeds never share shifted noise streams.
  x = hash_u32(hash_u32(idx ^ hash_u32(seed[0])) + seed[1])
  u1, u2 = to_unit(x), to_unit(hash_u32(x + jnp.uint32(0x9E3779B9)))
  normal = jnp.sqrt(-2.0 * jnp.log(u1)) * jnp.cos(2.0 * jnp.pi * u2)  # Box-Muller
  return jnp.clip(img + sigma * normal, 0.0, 1.0)


@pytree
class BloodParams:
  strength: float = 0.5
  cells: int = static(3)


@jax.jit
def blood_tint(image: jax.Array, key: jax.Array, params: BloodParams = BloodParams()) -> jax.Array:
  """Patches of blood: green and blue are absorbed, the wall turns dark red."""
  img = prep(image)
  h, w = img.shape[:2]
  (u,) = draws(key, "blood", field_cells(h, w, params.cells))
  m = jax.nn.sigmoid((smooth_field(u, h, w) - 0.5) / 0.3)[..., None]
  tinted = img * jnp.asarray([0.85, 0.30, 0.28], jnp.float32)
  return jnp.clip(img + jnp.clip(params.strength, 0.0, 1.0) * m * (tinted - img), 0.0, 1.0)


# ------------------------------------------------------------------------------------------ combined


@pytree
class ArtifactConfig:
  """Which artifacts are on (static flags: the perturbation flags of docs/architecture.md) and their params (traceable)."""
  lens_contamination: bool = static(False)
  mucus: bool = static(False)
  bubbles: bool = static(False)
  motion_blur: bool = static(False)
  sensor_noise: bool = static(False)
  blood: bool = static(False)
  lens_params: LensParams = dataclasses.field(default_factory=LensParams)
  mucus_params: MucusParams = dataclasses.field(default_factory=MucusParams)
  bubble_params: BubbleParams = dataclasses.field(default_factory=BubbleParams)
  motion_params: MotionBlurParams = dataclasses.field(default_factory=MotionBlurParams)
  noise_params: NoiseParams = dataclasses.field(default_factory=NoiseParams)
  blood_params: BloodParams = dataclasses.field(default_factory=BloodParams)


@jax.jit
def apply_artifacts(image: jax.Array, key: jax.Array, config: ArtifactConfig, *,
                    lens_key: jax.Array | None = None, target_xy: jax.Array | None = None) -> jax.Array:
  """All enabled artifacts in physical order. `key` is the frame's; `lens_key` (default: derived from `key`)
  should be the episode's so the film persists; `target_xy` puts the big bubble there (bubbles on)."""
  img = prep(image)
  # Order: the scene's motion blur, blood, mucus and bubbles, then the film on the lens (not motion-blurred),
  # then the sensor. Motion blur samples its input, so it runs first, on the given frame (a buffer); the
  # overlays are then not motion-blurred, a departure from physics (they move with the scene) that a few
  # pixels of blur at 85x64 do not show. Stages that read their input many times (samples, blobs) get it
  # materialised, or XLA recomputes the stages before them per read (see image_ops.materialize).
  if config.motion_blur:
    img = motion_blur(img, key, config.motion_params)
    if config.blood or config.mucus or config.bubbles or config.lens_contamination:
      img = materialize(img)
  if config.blood:
    img = blood_tint(img, fold(key, "blood"), config.blood_params)
  if config.mucus:
    img = mucus(img, fold(key, "mucus"), config.mucus_params)
  if config.bubbles:
    img = bubbles(img, fold(key, "bubbles"), config.bubble_params, target_xy)
  if config.lens_contamination:
    if config.blood or config.mucus or config.bubbles:
      img = materialize(img)
    img = lens_contamination(img, fold(key, "lens") if lens_key is None else lens_key, config.lens_params)
  if config.sensor_noise:
    img = sensor_noise(img, fold(key, "sensor"), config.noise_params)
  return img
