"""Small pure-JAX image operations shared by the artifact models (`artifacts`, `lens`).

All work on one HxWxC float32 image and compose with `jax.vmap`/`jax.jit`. Lengths are pixels; `scale`
maps lengths given for a 64-row image to the actual size.

Performance note (XLA CPU, measured): fusion recomputes a producer inside every consumer, so chains that
read a value many times (the two passes of a blur, a mask read five times) ran 10x slower, and
`optimization_barrier` is stripped on CPU. Dots are always materialised, so blurs are matmuls.
"""
from __future__ import annotations

import dataclasses
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.metrics.ssim import reflect_onehot


def pytree(cls: type) -> type:
  """A frozen dataclass registered as a pytree: fields are traced data unless marked `static`."""
  return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


def static(default):  # -> dataclasses.Field
  """A static (compile-time) dataclass field: counts and flags that fix shapes or which code runs."""
  return dataclasses.field(default=default, metadata=dict(static=True))


def fold(key: jax.Array, name: str) -> jax.Array:
  # docs/architecture.md: every draw is a fold_in by a stable name; crc32 is stable across processes, hash() is not.
  return jax.random.fold_in(key, zlib.crc32(name.encode()) & 0x7FFFFFFF)


def draws(key: jax.Array, name: str, *shapes: tuple[int, ...]) -> list[jax.Array]:
  """U(0, 1) arrays of the given shapes from one draw: every jax.random call is its own threefry in the
  compiled graph (~0.4 s of compile each), and a dozen of them made compiling dominate the tests."""
  sizes = [int(np.prod(sh)) for sh in shapes]
  u = jax.random.uniform(fold(key, name), (sum(sizes),), minval=1e-6, maxval=1.0 - 1e-6)
  cuts = np.cumsum(sizes)[:-1].tolist()
  return [part.reshape(sh) for part, sh in zip(jnp.split(u, cuts), shapes)]


def prep(image: jax.Array) -> jax.Array:
  image = jnp.asarray(image)
  if image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"expected an HxWx3 image, got shape {image.shape}")
  return image.astype(jnp.float32) / 255.0 if image.dtype == jnp.uint8 else image.astype(jnp.float32)


def scale(h: int, w: int) -> float:
  return min(h, w) / 64.0


def grid(h: int, w: int) -> tuple[jax.Array, jax.Array]:
  return jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")


def bilinear(img: jax.Array, yy: jax.Array, xx: jax.Array) -> jax.Array:
  """Samples img (HxWxC) at fractional row/column coordinates (H, W), clamping at the border."""
  h, w = img.shape[:2]
  yy, xx = jnp.clip(yy, 0.0, h - 1.0), jnp.clip(xx, 0.0, w - 1.0)
  y0, x0 = jnp.minimum(jnp.floor(yy), h - 2.0), jnp.minimum(jnp.floor(xx), w - 2.0)
  fy, fx = (yy - y0)[..., None], (xx - x0)[..., None]
  # Whole pixels (all channels) per index, one flat gather per corner and tap: measured fastest on CPU
  # (one gather for all taps was 20x slower).
  flat = img.reshape(h * w, -1)
  i = y0.astype(jnp.int32) * w + x0.astype(jnp.int32)
  top = flat[i] * (1.0 - fx) + flat[i + 1] * fx
  return top + fy * (flat[i + w] * (1.0 - fx) + flat[i + w + 1] * fx - top)


def blur(img: jax.Array, sigma: jax.Array | float, radius: int) -> jax.Array:
  """Separable gaussian (reflect boundary) with a traceable sigma and static support; sigma -> 0 is identity."""
  h, w = img.shape[:2]
  x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
  taps = jnp.exp(-0.5 * (x / jnp.maximum(sigma, 0.05)) ** 2)
  taps = taps / jnp.sum(taps)
  mh = jnp.einsum("k,kij->ij", taps, reflect_onehot(h, radius))
  mw = jnp.einsum("k,kij->ij", taps, reflect_onehot(w, radius))
  return jnp.einsum("vw,iwc->ivc", mw, jnp.einsum("ij,jwc->iwc", mh, img))


def lowpass(img: jax.Array, factor: int = 8) -> jax.Array:
  # A wide blur for the price of two small resizes instead of a 30-tap filter.
  h, w, c = img.shape
  small = jax.image.resize(img, (max(2, h // factor), max(2, w // factor), c), "linear", antialias=True)
  return jax.image.resize(small, (h, w, c), "linear")


def field_cells(h: int, w: int, cells: int) -> tuple[int, int]:
  gh, gw = (cells, max(2, round(cells * w / h))) if h <= w else (max(2, round(cells * h / w)), cells)
  return gh + 1, gw + 1


def smooth_field(u_cells: jax.Array, h: int, w: int) -> jax.Array:
  """Zero-mean, unit-std low-frequency noise (H, W) from uniform cell values (see `field_cells`)."""
  normal = jnp.sqrt(2.0) * jax.scipy.special.erfinv(2.0 * u_cells - 1.0)
  n = jax.image.resize(normal, (h, w), "cubic")
  return (n - jnp.mean(n)) / (jnp.std(n) + 1e-6)


def smoothstep(x: jax.Array) -> jax.Array:
  # A polynomial soft edge: per-pixel exp() (sigmoids, gaussians) dominated the blob artifacts' run time.
  x = jnp.clip(x, 0.0, 1.0)
  return x * x * (3.0 - 2.0 * x)


def bump(q: jax.Array) -> jax.Array:
  """A compact gaussian look-alike of the squared normalised distance q: 1 at 0, 0 from q = 1 on."""
  t = jnp.maximum(1.0 - q, 0.0)
  return t * t * t


def materialize(img: jax.Array) -> jax.Array:
  """img (HxWxC), computed once: an identity matmul over channels, which XLA never fuses away.

  XLA's CPU fusion otherwise re-evaluates the whole producer (e.g. mucus and bubbles) inside each of the
  lens' gathers and each read of the next stage: chained artifacts ran up to 10x slower than apart, and
  `optimization_barrier` is stripped on CPU. Contracting the channel axis keeps pixels in memory order (an
  identity over image rows transposed the producer: 5x slower). Equal to img up to float32 round-off.
  """
  return jnp.einsum("hwc,cd->hwd", img, np.eye(img.shape[-1], dtype=np.float32))


def screen(img: jax.Array, light: jax.Array) -> jax.Array:
  # Adds light without leaving [0, 1], like a highlight saturating the sensor.
  return 1.0 - (1.0 - img) * (1.0 - jnp.clip(light, 0.0, 1.0))


def hash_u32(x: jax.Array) -> jax.Array:
  """The 'lowbias32' integer hash (C. Wellons) on uint32: full avalanche, no visible pattern."""
  x = (x ^ (x >> 16)) * jnp.uint32(0x7FEB352D)
  x = (x ^ (x >> 15)) * jnp.uint32(0x846CA68B)
  return x ^ (x >> 16)


def to_unit(x: jax.Array) -> jax.Array:
  return ((x >> 8).astype(jnp.float32) + 1.0) / 16777216.0  # U(0, 1]: log() stays finite
