"""Image-space artifacts of real bronchoscopy: lens contamination, mucus, bubbles, motion blur, noise, blood.

Each artifact is a seeded pure function `(image_HxWx3 float32 in [0, 1], key, params) -> image`, jitted and
vmappable over images and keys. Params are frozen dataclasses registered as pytrees: float fields are data
(traceable, so a strength can be bisected or vmapped without recompiling), counts and flags are static
(they fix shapes or which code runs). Lengths are pixels of a 64-row image and scale with min(H, W).

`apply_artifacts` applies them in physical order: blood, mucus and bubbles sit in the scene, motion blur
smears the scene, the contamination sits on the lens (so it is not motion-blurred), noise is the sensor's.
Pass the episode's key as `lens_key` to keep one film on the lens for all frames of an episode.

Performance note (XLA CPU): fusion recomputes a producer inside every consumer, so chains that read a value
many times (two blur passes, a mask used five times) ran 10x slower; `optimization_barrier` is stripped on
CPU. Dots are always materialised, so blurs are matmuls and the per-lens fields go through one small blur.
"""
from __future__ import annotations

import dataclasses
import functools
import warnings
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.sim.ssim import reflect_onehot, ssim_batch


def _pytree(cls):
  return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


def _static(default):
  return dataclasses.field(default=default, metadata=dict(static=True))


def _fold(key: jax.Array, name: str) -> jax.Array:
  # DESIGN.md: every draw is a fold_in by a stable name; crc32 is stable across processes, hash() is not.
  return jax.random.fold_in(key, zlib.crc32(name.encode()) & 0x7FFFFFFF)


def _prep(image: jax.Array) -> jax.Array:
  image = jnp.asarray(image)
  if image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"expected an HxWx3 image, got shape {image.shape}")
  return image.astype(jnp.float32) / 255.0 if image.dtype == jnp.uint8 else image.astype(jnp.float32)


def _scale(h: int, w: int) -> float:
  return min(h, w) / 64.0


def _grid(h: int, w: int) -> tuple[jax.Array, jax.Array]:
  return jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")


def _bilinear(img: jax.Array, yy: jax.Array, xx: jax.Array) -> jax.Array:
  """Samples img (HxWxC) at fractional row/column coordinates (H, W), clamping at the border."""
  h, w = img.shape[:2]
  yy, xx = jnp.clip(yy, 0.0, h - 1.0), jnp.clip(xx, 0.0, w - 1.0)
  y0, x0 = jnp.minimum(jnp.floor(yy), h - 2.0), jnp.minimum(jnp.floor(xx), w - 2.0)
  fy, fx = (yy - y0)[..., None], (xx - x0)[..., None]
  # Whole pixels (all channels) per index, one flat gather per corner: measured fastest on CPU.
  flat = img.reshape(h * w, -1)
  i = y0.astype(jnp.int32) * w + x0.astype(jnp.int32)
  top = flat[i] * (1.0 - fx) + flat[i + 1] * fx
  return top + fy * (flat[i + w] * (1.0 - fx) + flat[i + w + 1] * fx - top)


def _blur(img: jax.Array, sigma: jax.Array | float, radius: int) -> jax.Array:
  """Separable gaussian (reflect boundary) with a traceable sigma and static support; sigma -> 0 is identity."""
  h, w = img.shape[:2]
  x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
  taps = jnp.exp(-0.5 * (x / jnp.maximum(sigma, 0.05)) ** 2)
  taps = taps / jnp.sum(taps)
  mh = jnp.einsum("k,kij->ij", taps, reflect_onehot(h, radius))
  mw = jnp.einsum("k,kij->ij", taps, reflect_onehot(w, radius))
  return jnp.einsum("vw,iwc->ivc", mw, jnp.einsum("ij,jwc->iwc", mh, img))


def _lowpass(img: jax.Array, factor: int = 8) -> jax.Array:
  # A wide blur for the price of two small resizes instead of a 30-tap filter.
  h, w, c = img.shape
  small = jax.image.resize(img, (max(2, h // factor), max(2, w // factor), c), "linear", antialias=True)
  return jax.image.resize(small, (h, w, c), "linear")


def _smooth_field(key: jax.Array, h: int, w: int, cells: int) -> jax.Array:
  """Zero-mean, unit-std low-frequency noise (H, W): about `cells` blobs along the short side."""
  gh, gw = (cells, max(2, round(cells * w / h))) if h <= w else (max(2, round(cells * h / w)), cells)
  n = jax.image.resize(jax.random.normal(key, (gh + 1, gw + 1)), (h, w), "cubic")
  return (n - jnp.mean(n)) / (jnp.std(n) + 1e-6)


def _screen(img: jax.Array, light: jax.Array) -> jax.Array:
  # Adds light without leaving [0, 1], like a highlight saturating the sensor.
  return 1.0 - (1.0 - img) * (1.0 - jnp.clip(light, 0.0, 1.0))


# ------------------------------------------------------------------------------------------ lens contamination


@_pytree
class LensParams:
  """Glycerol-like film on the lens (Gu et al. 2009: I = I0 * attenuation + scattered veil, both low-frequency).

  `strength` in [0, 1] scales every effect (0 is the identity); `calibrate_lens_strength` sets it so the mean
  SSIM to clean views hits a target (0.59 in the paper's contaminated-lens experiments).
  """
  strength: float = 0.5
  coverage: float = 0.85        # share of the lens under thick film at strength 1
  base_film: float = 0.3        # thin film everywhere, under the thick patches
  blur_px: float = 2.4          # defocus sigma under thick film at strength 1
  attenuation: float = 0.45     # light absorbed by the film
  veil: float = 0.35            # share of the scene's low-passed light scattered into each pixel
  haze: float = 0.10            # milky constant scatter
  haze_color: tuple[float, float, float] = (0.95, 0.93, 0.88)
  droplet_radius: float = 0.12  # largest droplet radius, fraction of min(H, W)
  refraction: float = 0.6       # droplet magnification: samples move this share towards the droplet centre
  smear_px: float = 5.0         # directional smear (a wiped lens) at strength 1
  cells: int = _static(4)       # film blobs along the short side
  droplets: int = _static(5)
  smear_taps: int = _static(5)
  blur_radius_px: int = _static(6)


def _lens_fields(key: jax.Array, h: int, w: int, p: LensParams) -> jax.Array:
  """(H, W, 4): film thickness, droplet displacement (dy, dx), droplet rim. Scene-free.

  Computed at half resolution and upsampled: out-of-focus dirt has no sharp edge, it costs a quarter, and
  the upsampling is a dot (a resize), which XLA materialises once instead of recomputing the fields
  inside each of the 20 gathers and 5 uses that read them.
  """
  s = jnp.clip(p.strength, 0.0, 1.0)
  hl, wl = (h + 1) // 2, (w + 1) // 2
  # Low-res pixel centres in full-res pixel units (jax.image.resize's half-pixel convention).
  yy = ((jnp.arange(hl, dtype=jnp.float32) + 0.5) * h / hl - 0.5)[:, None]
  xx = ((jnp.arange(wl, dtype=jnp.float32) + 0.5) * w / wl - 0.5)[None, :]
  n = _smooth_field(_fold(key, "film"), hl, wl, p.cells)
  # The threshold falls as strength rises, so patches only grow with strength (bisection relies on it).
  thr = 1.6 - 3.2 * p.coverage * s
  film = p.base_film + (1.0 - p.base_film) * jax.nn.sigmoid((n - thr) / 0.35)
  k = jax.random.split(_fold(key, "droplets"), 3)
  cy = jax.random.uniform(k[0], (p.droplets, 1, 1), minval=0.1, maxval=0.9) * h
  cx = jax.random.uniform(k[1], (p.droplets, 1, 1), minval=0.1, maxval=0.9) * w
  r = jax.random.uniform(k[2], (p.droplets, 1, 1), minval=0.4, maxval=1.0) * p.droplet_radius * min(h, w)
  rho = jnp.sqrt((yy - cy) ** 2 + (xx - cx) ** 2) / r
  # Droplets are tiny plano-convex lenses: sampling towards the centre magnifies. Their rims look dark
  # because light leaving at grazing angles is reflected away.
  inside = jnp.clip(1.0 - rho * rho, 0.0, 1.0) * p.refraction * s
  film = jnp.maximum(film, jnp.max(jax.nn.sigmoid((1.0 - rho) / 0.15), axis=0))
  fields = jnp.stack([film, -jnp.sum((yy - cy) * inside, axis=0), -jnp.sum((xx - cx) * inside, axis=0),
                      jnp.max(jnp.exp(-(((rho - 1.0) / 0.25) ** 2)), axis=0)], axis=-1)
  return jax.image.resize(fields, (h, w, 4), "linear")


@functools.partial(jax.jit, static_argnames=("height", "width"))
def lens_film_mask(key: jax.Array, height: int, width: int, params: LensParams = LensParams()) -> jax.Array:
  """The film thickness (H, W) in [0, 1]. It depends on key, size and params only, never on the scene: the
  dirt is attached to the lens, so one key gives one film for a whole episode."""
  return jnp.clip(_lens_fields(key, height, width, params)[..., 0], 0.0, 1.0)


@jax.jit
def lens_contamination(image: jax.Array, key: jax.Array, params: LensParams = LensParams()) -> jax.Array:
  """Droplet refraction and smear, defocus blur, attenuation and scattered veil, all under the film."""
  img = _prep(image)
  h, w = img.shape[:2]
  sc = _scale(h, w)
  s = jnp.clip(params.strength, 0.0, 1.0)
  f = _lens_fields(key, h, w, params)
  m, dy, dx, rim = f[..., 0:1], f[..., 1], f[..., 2], f[..., 3:4]
  yy, xx = _grid(h, w)
  # A wiped film smears light along one direction, fixed per lens like the film itself.
  theta = jax.random.uniform(_fold(key, "smear"), (), minval=0.0, maxval=jnp.pi)
  sy, sx = params.smear_px * sc * s * jnp.sin(theta), params.smear_px * sc * s * jnp.cos(theta)
  taps = [_bilinear(img, yy + dy + t * sy, xx + dx + t * sx) for t in np.linspace(-0.5, 0.5, params.smear_taps)]
  warped = taps[params.smear_taps // 2]
  x = warped + m * (sum(taps) / params.smear_taps - warped)
  # Out-of-focus dirt blurs in proportion to its thickness.
  radius = max(1, round(params.blur_radius_px * sc))
  x = x + m * (_blur(x, params.blur_px * sc * s, radius) - x)
  glow = _lowpass(x)
  x = x * (1.0 - s * (params.attenuation * m + 0.15 * rim))
  x = x + s * m * (params.veil * glow + params.haze * jnp.asarray(params.haze_color, jnp.float32))
  return jnp.clip(x, 0.0, 1.0)


@jax.jit
def mean_lens_ssim(clean_BxHxWx3: jax.Array, keys_B: jax.Array, params: LensParams = LensParams()) -> jax.Array:
  """Mean SSIM between clean views and their contaminated versions (one lens key per view)."""
  clean = jax.vmap(_prep)(clean_BxHxWx3)
  dirty = jax.vmap(lens_contamination, in_axes=(0, 0, None))(clean, keys_B, params)
  return jnp.mean(ssim_batch(dirty, clean))


def calibrate_lens_strength(clean_images: jax.Array, key: jax.Array, target: float = 0.59,
                            params: LensParams = LensParams(), iters: int = 16, tol: float = 2e-3) -> float:
  """Bisects `strength` so that the mean SSIM(contaminated, clean) over the batch is `target`.

  Each view gets its own lens key (split from `key`): the answer averages over films instead of fitting one.
  Calibrate on final renders: on low-detail images blur barely lowers SSIM (ANCHORS.md).
  """
  clean = jnp.asarray(clean_images)
  keys = jax.random.split(key, clean.shape[0])

  def score(s: float) -> float:
    return float(mean_lens_ssim(clean, keys, dataclasses.replace(params, strength=jnp.float32(s))))

  lo, hi = 0.0, 1.0
  if score(hi) > target:
    warnings.warn(f"lens contamination at strength 1 keeps the mean SSIM above {target}", stacklevel=2)
    return hi
  for _ in range(iters):
    mid = 0.5 * (lo + hi)
    got = score(mid)
    if abs(got - target) < tol:
      return mid
    lo, hi = (mid, hi) if got > target else (lo, mid)  # SSIM falls as strength rises
  return 0.5 * (lo + hi)


# ------------------------------------------------------------------------------------------ mucus and bubbles


@_pytree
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
  count: int = _static(3)


@jax.jit
def mucus(image: jax.Array, key: jax.Array, params: MucusParams = MucusParams()) -> jax.Array:
  img = _prep(image)
  h, w = img.shape[:2]
  p, n = params, params.count
  s = jnp.clip(p.strength, 0.0, 1.0)
  k = jax.random.split(_fold(key, "mucus"), 5)
  cy = jax.random.uniform(k[0], (n,), minval=0.1, maxval=0.9) * h
  cx = jax.random.uniform(k[1], (n,), minval=0.1, maxval=0.9) * w
  a = jax.random.uniform(k[2], (n,), minval=p.size_min, maxval=p.size_max) * min(h, w)
  b = a / jax.random.uniform(k[3], (n,), minval=1.0, maxval=jnp.maximum(p.aspect_max, 1.0))
  ang = jax.random.uniform(k[4], (n,), minval=0.0, maxval=jnp.pi)
  yy, xx = _grid(h, w)
  # Mucus reflects the headlight, so it is bright where the wall behind is lit, not a flat grey. Shading
  # from the clean scene (not the running composite) keeps each blob's cost independent of the others.
  shade = jnp.asarray(p.color, jnp.float32) * (0.55 + 0.45 * jnp.mean(img, axis=-1, keepdims=True))
  for i in range(n):
    u = (xx - cx[i]) * jnp.cos(ang[i]) + (yy - cy[i]) * jnp.sin(ang[i])
    v = (yy - cy[i]) * jnp.cos(ang[i]) - (xx - cx[i]) * jnp.sin(ang[i])
    rho2 = (u / a[i]) ** 2 + (v / b[i]) ** 2
    alpha = p.opacity * s * jax.nn.sigmoid((1.0 - jnp.sqrt(rho2)) / p.edge) * (1.0 - 0.3 * jnp.minimum(rho2, 1.0))
    img = img + alpha[..., None] * (shade - img)
    # The wet dome mirrors the headlight just off its centre (light and camera sit together).
    spot = jnp.exp(-((u + 0.3 * a[i]) ** 2 + (v + 0.3 * b[i]) ** 2) / (2.0 * (0.25 * b[i]) ** 2))
    img = _screen(img, (p.highlight * s * spot)[..., None])
  return jnp.clip(img, 0.0, 1.0)


@_pytree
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
  count: int = _static(4)


def _one_bubble(img, tint, yy, xx, cy, cx, r, opacity, p: BubbleParams, s):
  rho = jnp.sqrt((yy - cy) ** 2 + (xx - cx) ** 2) / r
  inside = jax.nn.sigmoid((1.0 - rho) / 0.04)[..., None]
  # The membrane mirrors the lit scene, more towards the top: a gradient, so it reads as a sphere.
  film = tint * (0.85 - 0.25 * ((yy - cy) / r))[..., None]
  inner = img * (1.0 - p.darken * s)
  img = img + inside * (inner + opacity * s * (film - inner) - img)
  ring = jnp.exp(-(((rho - 1.0 + 0.5 * p.rim_width) / (0.5 * p.rim_width)) ** 2))
  spot = jnp.exp(-((yy - cy + 0.4 * r) ** 2 + (xx - cx + 0.4 * r) ** 2) / (2.0 * (0.12 * r) ** 2))
  return _screen(img, (s * (p.rim * ring + p.highlight * spot))[..., None])


@jax.jit
def bubbles(image: jax.Array, key: jax.Array, params: BubbleParams = BubbleParams(),
            center_xy: jax.Array | None = None) -> jax.Array:
  """Small bubbles at random, plus one big bubble centred on `center_xy` if given (pixel coordinates as
  `Camera.project` gives them: x right, y down, pixel (i, j) centred at (j + 0.5, i + 0.5))."""
  img = _prep(image)
  h, w = img.shape[:2]
  p, n = params, params.count
  s = jnp.clip(p.strength, 0.0, 1.0)
  k = jax.random.split(_fold(key, "bubbles"), 3)
  cy = jax.random.uniform(k[0], (n,), minval=0.05, maxval=0.95) * h
  cx = jax.random.uniform(k[1], (n,), minval=0.05, maxval=0.95) * w
  r = jax.random.uniform(k[2], (n,), minval=p.radius_min, maxval=p.radius_max) * min(h, w)
  tint = 0.5 * jnp.mean(img, axis=(0, 1)) / jnp.maximum(jnp.max(jnp.mean(img, axis=(0, 1))), 1e-3) + 0.45
  yy, xx = _grid(h, w)
  for i in range(n):
    img = _one_bubble(img, tint, yy, xx, cy[i], cx[i], r[i], 0.0, p, s)
  if center_xy is not None:
    c = jnp.asarray(center_xy, jnp.float32) - 0.5
    img = _one_bubble(img, tint, yy, xx, c[1], c[0], p.big_radius * min(h, w), p.big_opacity, p, s)
  return jnp.clip(img, 0.0, 1.0)


# ------------------------------------------------------------------------------------------ motion, sensor, blood


@_pytree
class MotionBlurParams:
  """The scene moving during the exposure: a line of `length_px` at `angle_deg` (0 = +x right, 90 = +y
  down) plus a radial `zoom` (share of the distance to the image centre swept: forward/backward)."""
  length_px: float = 4.0
  angle_deg: float = 0.0
  zoom: float = 0.0
  taps: int = _static(5)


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
  img = _prep(image)
  h, w = img.shape[:2]
  yy, xx = _grid(h, w)
  length, ang = params.length_px * _scale(h, w), jnp.deg2rad(params.angle_deg)
  cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
  acc = 0.0
  for t in np.linspace(-0.5, 0.5, params.taps):
    zoom = 1.0 + t * params.zoom
    acc = acc + _bilinear(img, cy + (yy - cy) * zoom + t * length * jnp.sin(ang),
                          cx + (xx - cx) * zoom + t * length * jnp.cos(ang))
  return jnp.clip(acc / params.taps, 0.0, 1.0)


@_pytree
class NoiseParams:
  read_sigma: float = 0.01      # signal-independent read noise
  shot_sigma: float = 0.02      # photon noise, grows with sqrt(signal)


@jax.jit
def sensor_noise(image: jax.Array, key: jax.Array, params: NoiseParams = NoiseParams()) -> jax.Array:
  img = _prep(image)
  sigma = params.read_sigma + params.shot_sigma * jnp.sqrt(img)
  return jnp.clip(img + sigma * jax.random.normal(_fold(key, "noise"), img.shape), 0.0, 1.0)


@_pytree
class BloodParams:
  strength: float = 0.5
  cells: int = _static(3)


@jax.jit
def blood_tint(image: jax.Array, key: jax.Array, params: BloodParams = BloodParams()) -> jax.Array:
  """Patches of blood: green and blue are absorbed, the wall turns dark red."""
  img = _prep(image)
  h, w = img.shape[:2]
  m = jax.nn.sigmoid((_smooth_field(_fold(key, "blood"), h, w, params.cells) - 0.5) / 0.3)[..., None]
  tinted = img * jnp.asarray([0.85, 0.30, 0.28], jnp.float32)
  return jnp.clip(img + jnp.clip(params.strength, 0.0, 1.0) * m * (tinted - img), 0.0, 1.0)


# ------------------------------------------------------------------------------------------ combined


@_pytree
class ArtifactConfig:
  """Which artifacts are on (static flags: DESIGN.md's perturbation flags) and their params (traceable)."""
  lens_contamination: bool = _static(False)
  mucus: bool = _static(False)
  bubbles: bool = _static(False)
  motion_blur: bool = _static(False)
  sensor_noise: bool = _static(False)
  blood: bool = _static(False)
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
  img = _prep(image)
  if config.blood:
    img = blood_tint(img, _fold(key, "blood"), config.blood_params)
  if config.mucus:
    img = mucus(img, _fold(key, "mucus"), config.mucus_params)
  if config.bubbles:
    img = bubbles(img, _fold(key, "bubbles"), config.bubble_params, target_xy)
  if config.motion_blur:
    img = motion_blur(img, key, config.motion_params)
  if config.lens_contamination:
    img = lens_contamination(img, _fold(key, "lens") if lens_key is None else lens_key, config.lens_params)
  if config.sensor_noise:
    img = sensor_noise(img, _fold(key, "sensor"), config.noise_params)
  return img
