"""Structural similarity (SSIM) in pure JAX, matching scikit-image's gaussian-weighted SSIM.

The paper scores closed-loop runs by the SSIM between the final frames and the target view, and the lens
contamination is calibrated to a mean SSIM of 0.59. Both numbers are only comparable to the paper's if our
SSIM is the reference one, so this module reproduces

  skimage.metrics.structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                        channel_axis=-1, data_range=1)

exactly (within float32 round-off, < 1e-4): scipy.ndimage's truncate=3.5 gaussian, its 'reflect' boundary
(half-sample symmetric, numpy's 'symmetric'), the population covariance, K1=0.01, K2=0.03, the crop of
(win_size-1)//2 border pixels and the per-channel mean.

Every public function is jitted (sigma and win_size static) and composes with `jax.vmap` and outer jits.
Images are HxWxC or HxW floats; a batch is a leading axis.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

K1 = 0.01
K2 = 0.03
# skimage fixes truncate=3.5 whenever gaussian_weights=True, so that sigma=1.5 gives Wang et al.'s 11-tap window.
TRUNCATE = 3.5


def gaussian_taps(sigma: float, truncate: float = TRUNCATE) -> np.ndarray:
  """The 1-D kernel (float64) scipy.ndimage.gaussian_filter1d uses: radius int(truncate*sigma+0.5), normalised."""
  radius = int(truncate * float(sigma) + 0.5)
  x = np.arange(-radius, radius + 1, dtype=np.float64)
  w = np.exp(-0.5 * (x / float(sigma)) ** 2)
  return w / w.sum()


def reflect_index(n: int, radius: int) -> np.ndarray:
  """(n, 2r+1) input indices each tap reads under scipy's 'reflect' (d c b a | a b c d | d c b a) boundary,
  reflecting again for kernels longer than the image, as scipy does."""
  j = np.arange(n)[:, None] + np.arange(-radius, radius + 1)[None, :]
  period = 2 * n
  j = np.mod(j, period)
  return np.where(j < n, j, period - 1 - j)


@functools.lru_cache(maxsize=None)
def reflect_onehot(n: int, radius: int) -> np.ndarray:
  """(2r+1, n, n) float32: O[k, i, j] = 1 where tap k of output i reads input j. With traced taps w,
  einsum('k,kij->ij', w, O) is the filter as a matrix."""
  o = np.zeros((2 * radius + 1, n, n), np.float32)
  idx = reflect_index(n, radius)
  for k in range(2 * radius + 1):
    np.add.at(o[k], (np.arange(n), idx[:, k]), 1.0)
  return o


@functools.lru_cache(maxsize=None)
def gaussian_matrix(n: int, sigma: float) -> np.ndarray:
  """(n, n) float32 matrix M with M @ x = scipy.ndimage.gaussian_filter1d(x, sigma, mode='reflect',
  truncate=3.5) along the first axis; built in float64 so the boundary folds add up exactly."""
  taps = gaussian_taps(sigma).astype(np.float64)
  o = reflect_onehot(n, (taps.shape[0] - 1) // 2).astype(np.float64)
  return np.einsum("k,kij->ij", taps, o).astype(np.float32)


def gaussian_filter_hw(x_HxWxC: jax.Array, sigma: float = 1.5) -> jax.Array:
  """Separable gaussian over the two spatial axes (channels apart), as scipy.ndimage with mode='reflect'.

  Two small matmuls, not shifted adds: XLA's CPU fusion otherwise merges both passes into one loop and
  recomputes the first pass for every tap of the second (11x the work); a dot is always materialised.
  """
  h, w = x_HxWxC.shape[:2]
  x = jnp.einsum("ij,jwc->iwc", gaussian_matrix(h, float(sigma)), x_HxWxC, precision="highest")
  return jnp.einsum("vw,iwc->ivc", gaussian_matrix(w, float(sigma)), x, precision="highest")


def _as_hwc(x: jax.Array) -> jax.Array:
  x = jnp.asarray(x, jnp.float32)
  if x.ndim == 2:
    return x[..., None]
  if x.ndim != 3:
    raise ValueError(f"expected an HxW or HxWxC image, got shape {x.shape}")
  return x


def _check_size(shape: tuple[int, ...], win_size: int) -> None:
  if win_size % 2 != 1:
    raise ValueError(f"win_size must be odd, got {win_size}")
  if shape[0] < win_size or shape[1] < win_size:
    raise ValueError(f"win_size {win_size} exceeds image extent {shape[:2]} (skimage raises here too)")


class _Moments(NamedTuple):
  """Per-image statistics; with them a pair needs only one more filter pass (the cross term)."""
  centred: jax.Array   # x - c, HxWxC
  offset: jax.Array    # c, the per-channel mean, shape (C,)
  mean: jax.Array      # filter(x - c)
  sq: jax.Array        # filter((x - c)^2)


def _moments(x_HxWxC: jax.Array, sigma: float) -> _Moments:
  # Variances come as E[x^2] - E[x]^2, which cancels catastrophically in float32 on bright flat regions
  # (skimage works in float64). Both terms are shift-invariant, so subtracting each image's channel mean
  # first keeps the operands small and the float32 result within ~1e-6 of float64.
  c = jnp.mean(x_HxWxC, axis=(0, 1))
  xc = x_HxWxC - c
  return _Moments(xc, c, gaussian_filter_hw(xc, sigma), gaussian_filter_hw(xc * xc, sigma))


def _ssim_map_from_moments(ma: _Moments, mb: _Moments, data_range: jax.Array | float,
                           sigma: float) -> jax.Array:
  cross = gaussian_filter_hw(ma.centred * mb.centred, sigma)
  vx = ma.sq - ma.mean * ma.mean
  vy = mb.sq - mb.mean * mb.mean
  vxy = cross - ma.mean * mb.mean
  ux = ma.mean + ma.offset
  uy = mb.mean + mb.offset
  c1 = (K1 * data_range) ** 2
  c2 = (K2 * data_range) ** 2
  num = (2.0 * ux * uy + c1) * (2.0 * vxy + c2)
  den = (ux * ux + uy * uy + c1) * (vx + vy + c2)
  return num / den


def _crop_mean(s_HxWxC: jax.Array, win_size: int) -> jax.Array:
  # skimage ignores a filter-radius strip around the edges; every channel has the same count of pixels,
  # so the mean over all cropped values equals the mean of the per-channel means.
  pad = (win_size - 1) // 2
  h, w = s_HxWxC.shape[:2]
  return jnp.mean(s_HxWxC[pad:h - pad, pad:w - pad])


def _map_hwc(a, b, data_range, sigma: float, win_size: int) -> jax.Array:
  """The SSIM map of two images as HxWxC, after the shape checks both public functions need."""
  if a.shape != b.shape:
    raise ValueError(f"images differ in shape: {a.shape} vs {b.shape}")
  a3, b3 = _as_hwc(a), _as_hwc(b)
  _check_size(a3.shape, win_size)
  return _ssim_map_from_moments(_moments(a3, sigma), _moments(b3, sigma), data_range, sigma)


@functools.partial(jax.jit, static_argnames=("sigma", "win_size"))
def ssim_map(a: jax.Array, b: jax.Array, *, data_range: float = 1.0, sigma: float = 1.5,
             win_size: int = 11) -> jax.Array:
  """The local SSIM map (skimage's `full=True` S, uncropped), same shape as the inputs."""
  return _map_hwc(a, b, data_range, sigma, win_size).reshape(a.shape)


@functools.partial(jax.jit, static_argnames=("sigma", "win_size"))
def ssim(a: jax.Array, b: jax.Array, *, data_range: float = 1.0, sigma: float = 1.5,
         win_size: int = 11) -> jax.Array:
  """Mean SSIM of two HxWxC (or HxW) float images, a float32 scalar (1.0 for identical images)."""
  return _crop_mean(_map_hwc(a, b, data_range, sigma, win_size), win_size)


@functools.partial(jax.jit, static_argnames=("sigma", "win_size"))
def ssim_batch(a_BxHxWxC: jax.Array, b_BxHxWxC: jax.Array, *, data_range: float = 1.0,
               sigma: float = 1.5, win_size: int = 11) -> jax.Array:
  """SSIM of corresponding pairs along a leading batch axis: shape (B,)."""
  fn = functools.partial(ssim, data_range=data_range, sigma=sigma, win_size=win_size)
  return jax.vmap(fn)(a_BxHxWxC, b_BxHxWxC)


@functools.partial(jax.jit, static_argnames=("sigma", "win_size"))
def ssim_matrix(a_NxHxWxC: jax.Array, b_MxHxWxC: jax.Array, *, data_range: float = 1.0,
                sigma: float = 1.5, win_size: int = 11) -> jax.Array:
  """SSIM of every pair (a_i, b_j): shape (N, M). Each image's own statistics are filtered once.

  Rows are mapped sequentially (`lax.map`) and columns vectorised, so memory stays at M images' worth of
  intermediates however long N is (e.g. the final 30 frames of a run against a few target views).
  """
  if a_NxHxWxC.shape[1:] != b_MxHxWxC.shape[1:]:
    raise ValueError(f"image shapes differ: {a_NxHxWxC.shape[1:]} vs {b_MxHxWxC.shape[1:]}")
  a3 = jax.vmap(_as_hwc)(a_NxHxWxC)
  b3 = jax.vmap(_as_hwc)(b_MxHxWxC)
  _check_size(a3.shape[1:], win_size)
  mom = functools.partial(_moments, sigma=sigma)
  ma, mb = jax.vmap(mom)(a3), jax.vmap(mom)(b3)

  def pair(one_a: _Moments, one_b: _Moments) -> jax.Array:
    return _crop_mean(_ssim_map_from_moments(one_a, one_b, data_range, sigma), win_size)

  def row(one_a: _Moments) -> jax.Array:
    return jax.vmap(pair, in_axes=(None, 0))(one_a, mb)

  return jax.lax.map(row, ma)


def image_moments(images_NxHxWxC: jax.Array, *, sigma: float = 1.5, win_size: int = 11) -> _Moments:
  """Each image's own filtered statistics, batched: computed once, reused by every `ssim_column` call."""
  x = jax.vmap(_as_hwc)(images_NxHxWxC)
  _check_size(x.shape[1:], win_size)
  return jax.vmap(functools.partial(_moments, sigma=sigma))(x)


def ssim_column(moments: _Moments, j: jax.Array, *, data_range: float = 1.0, sigma: float = 1.5,
                win_size: int = 11) -> jax.Array:
  """SSIM of every image against image `j` of the same batch, from `image_moments`: column j of
  `ssim_matrix(images, images)` at one filter pass per image (the cross term) instead of three."""
  one = jax.tree.map(lambda m: jax.lax.dynamic_index_in_dim(m, j, axis=0, keepdims=False), moments)
  return jax.vmap(lambda m: _crop_mean(_ssim_map_from_moments(m, one, data_range, sigma), win_size))(moments)


def best_pair(a_NxHxWxC: jax.Array, b_MxHxWxC: jax.Array, **kwargs) -> tuple[jax.Array, jax.Array, jax.Array]:
  """The highest-SSIM pair: (ssim, i, j), e.g. the best final frame against the target view(s)."""
  m = ssim_matrix(a_NxHxWxC, b_MxHxWxC, **kwargs)
  flat = jnp.argmax(m)
  i, j = jnp.unravel_index(flat, m.shape)
  return m[i, j], i, j
