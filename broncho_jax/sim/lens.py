"""Lens contamination (glycerol-like film on the scope's lens) and its calibration to a target SSIM.

The Gu et al. (2009) dirty-lens model: the image is blurred and attenuated under a low-frequency film and a
veil of scattered light is added, plus what a wiped glycerol film does besides: droplets refract, the
uneven film distorts ("significant optical distortion", paper), and the wipe leaves directional streaks.
Everything depends on the key and the image size only, never on the scene: the film is attached to the
lens, so one key gives one film for every frame of an episode.

The paper's glycerol reduced the SSIM between clean and soiled views to 0.59; `calibrate_lens_strength`
bisects `LensParams.strength` to such a target on a batch of clean views.
"""
from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.sim.image_ops import bilinear, blur, draws, field_cells, grid, lowpass, prep, pytree, scale
from broncho_jax.sim.image_ops import smooth_field, static
from broncho_jax.metrics.ssim import ssim_batch


@pytree
class LensParams:
  """Glycerol-like film on the lens (Gu et al. 2009: I = I0 * attenuation + scattered veil, both low-frequency).

  `strength` in [0, 1] scales every effect (0 is the identity); `calibrate_lens_strength` sets it so the mean
  SSIM to clean views hits a target (0.59 in the paper's contaminated-lens experiments).
  """
  # 0.66 gave mean SSIM 0.589 on the phantom's real-style renders along the expert flights (renderer of
  # 2026-12-12, one film per trajectory); recalibrate with calibrate_lens_strength when the look changes.
  strength: float = 0.66
  coverage: float = 0.85        # share of the lens under thick film at strength 1
  base_film: float = 0.3        # thin film everywhere, under the thick patches
  blur_px: float = 2.4          # defocus sigma under thick film at strength 1
  attenuation: float = 0.45     # light absorbed by the film
  veil: float = 0.45            # share of the scene's low-passed light scattered into each pixel
  haze: float = 0.15            # milky constant scatter
  haze_color: tuple[float, float, float] = (0.95, 0.93, 0.88)
  droplet_radius: float = 0.12  # largest droplet radius, fraction of min(H, W)
  refraction: float = 0.6       # droplet magnification: samples move this share towards the droplet centre
  prism_px: float = 2.5         # wavy distortion: the uneven film bends rays by up to ~this many pixels
  speckle: float = 0.45         # streaky film texture in the transmission (std, at strength 1)
  smear_px: float = 5.0         # directional smear (a wiped lens) at strength 1
  cells: int = static(4)        # film blobs along the short side
  droplets: int = static(5)
  streaks: int = static(16)
  smear_taps: int = static(3)
  blur_radius_px: int = static(6)


def _lens_fields(key: jax.Array, h: int, w: int, p: LensParams) -> tuple[jax.Array, jax.Array]:
  """(H, W, 5) film thickness, displacement (dy, dx), droplet rim, streak texture; and the smear angle.

  Computed at half resolution and upsampled: out-of-focus dirt has no sharp edge, it costs a quarter, and
  the upsampling is a dot (a resize), which XLA materialises once instead of recomputing the fields
  inside each of the 12 gathers and the other uses that read them.
  """
  s = jnp.clip(p.strength, 0.0, 1.0)
  hl, wl = (h + 1) // 2, (w + 1) // 2
  # Low-res pixel centres in full-res pixel units (jax.image.resize's half-pixel convention).
  yy = ((jnp.arange(hl, dtype=jnp.float32) + 0.5) * h / hl - 0.5)[:, None]
  xx = ((jnp.arange(wl, dtype=jnp.float32) + 0.5) * w / wl - 0.5)[None, :]
  nd, ns = p.droplets, p.streaks
  u_cells, ud, us, ut = draws(key, "lens", field_cells(hl, wl, p.cells), (3, nd, 1, 1), (4, ns, 1, 1), ())
  n = smooth_field(u_cells, hl, wl)
  # A wiped film smears light along one direction, fixed per lens like the film itself.
  theta = ut * jnp.pi
  # The threshold falls as strength rises, so patches only grow with strength (bisection relies on it).
  thr = 1.6 - 3.2 * p.coverage * s
  film = p.base_film + (1.0 - p.base_film) * jax.nn.sigmoid((n - thr) / 0.35)
  cy, cx = (0.1 + 0.8 * ud[0]) * h, (0.1 + 0.8 * ud[1]) * w
  r = (0.4 + 0.6 * ud[2]) * p.droplet_radius * min(h, w)
  rho = jnp.sqrt((yy - cy) ** 2 + (xx - cx) ** 2) / r
  # Droplets are tiny plano-convex lenses: sampling towards the centre magnifies. Their rims look dark
  # because light leaving at grazing angles is reflected away.
  inside = jnp.clip(1.0 - rho * rho, 0.0, 1.0) * p.refraction * s
  film = jnp.maximum(film, jnp.max(jax.nn.sigmoid((1.0 - rho) / 0.15), axis=0))
  # The film is a thin uneven lens too: its thickness gradient acts as a prism (the "significant optical
  # distortion" the paper reports for glycerol), normalised so `prism_px` is the typical shift.
  gy, gx = jnp.gradient(n)
  g = p.prism_px * scale(h, w) * s / (jnp.sqrt(jnp.mean(gy * gy + gx * gx)) + 1e-6)
  # Wiped glycerol leaves streaks along the wipe: a random field whose spectrum lies across the smear
  # direction (a sum of cosines with periods of 3-9 px), not isotropic grain that reads as sensor noise.
  psi = theta + 0.5 * jnp.pi + 1.2 * (us[0] - 0.5)
  freq = 1.0 / ((3.0 + 6.0 * us[1]) * scale(h, w))
  phase = 2.0 * jnp.pi * us[2]
  amp = 0.5 + 0.5 * us[3]
  # cos(a y + b x + phase) = cos(a y) cos(b x + phase) - sin(a y) sin(b x + phase): 1-D tables and one
  # small matmul instead of a cosine per pixel per streak (which took half the lens' time).
  ay = (2.0 * jnp.pi * freq * jnp.sin(psi))[:, 0, 0, None] * yy[None, :, 0]  # (S, hl)
  bx = (2.0 * jnp.pi * freq * jnp.cos(psi))[:, 0, 0, None] * xx[None, 0, :] + phase[:, 0, 0, None]  # (S, wl)
  a = amp[:, 0, 0, None] * jnp.sqrt(2.0 / jnp.sum(amp * amp))  # unit std
  grain = jnp.concatenate([a * jnp.cos(ay), -a * jnp.sin(ay)]).T @ jnp.concatenate([jnp.cos(bx), jnp.sin(bx)])
  dy = g * gy - jnp.sum((yy - cy) * inside, axis=0)
  dx = g * gx - jnp.sum((xx - cx) * inside, axis=0)
  rim = jnp.max(jnp.exp(-(((rho - 1.0) / 0.25) ** 2)), axis=0)
  fields = jnp.stack([film, dy, dx, rim, grain], axis=-1)
  return jax.image.resize(fields, (h, w, 5), "linear"), theta


@functools.partial(jax.jit, static_argnames=("height", "width"))
def lens_film_mask(key: jax.Array, height: int, width: int, params: LensParams = LensParams()) -> jax.Array:
  """The film thickness (H, W) in [0, 1]. It depends on key, size and params only, never on the scene: the
  dirt is attached to the lens, so one key gives one film for a whole episode."""
  return jnp.clip(_lens_fields(key, height, width, params)[0][..., 0], 0.0, 1.0)


@jax.jit
def lens_contamination(image: jax.Array, key: jax.Array, params: LensParams = LensParams()) -> jax.Array:
  """Droplet refraction and smear, defocus blur, attenuation and scattered veil, all under the film."""
  img = prep(image)
  h, w = img.shape[:2]
  sc = scale(h, w)
  s = jnp.clip(params.strength, 0.0, 1.0)
  f, theta = _lens_fields(key, h, w, params)
  m, dy, dx, rim, grain = f[..., 0:1], f[..., 1], f[..., 2], f[..., 3:4], f[..., 4:5]
  yy, xx = grid(h, w)
  sy, sx = params.smear_px * sc * s * jnp.sin(theta), params.smear_px * sc * s * jnp.cos(theta)
  taps = [bilinear(img, yy + dy + t * sy, xx + dx + t * sx) for t in np.linspace(-0.5, 0.5, params.smear_taps)]
  warped = taps[params.smear_taps // 2]
  x = warped + m * (sum(taps) / params.smear_taps - warped)
  # Out-of-focus dirt blurs in proportion to its thickness.
  radius = max(1, round(params.blur_radius_px * sc))
  x = x + m * (blur(x, params.blur_px * sc * s, radius) - x)
  glow = lowpass(x)
  x = x * (1.0 - s * (params.attenuation * m + 0.15 * rim)) * (1.0 + s * params.speckle * m * grain)
  x = x + s * m * (params.veil * glow + params.haze * jnp.asarray(params.haze_color, jnp.float32))
  return jnp.clip(x, 0.0, 1.0)


@jax.jit
def mean_lens_ssim(clean_BxHxWx3: jax.Array, keys_B: jax.Array, params: LensParams = LensParams()) -> jax.Array:
  """Mean SSIM between clean views and their contaminated versions (one lens key per view)."""
  clean = jax.vmap(prep)(clean_BxHxWx3)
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
    # A Python float, as in LensParams(), so every strength shares one compiled function with callers'.
    return float(mean_lens_ssim(clean, keys, dataclasses.replace(params, strength=float(s))))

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
