"""SSIM in JAX against scikit-image's gaussian-weighted SSIM (the reference the paper's numbers use)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import ndimage
from skimage.metrics import structural_similarity

from broncho_jax.metrics.ssim import (best_pair, gaussian_filter_hw, image_moments, ssim, ssim_batch, ssim_column,
                                      ssim_map, ssim_matrix)

TOL = 1e-4


def _reference(a: np.ndarray, b: np.ndarray, data_range: float = 1.0, full: bool = False):
  # float64 copies of the same float32 values: the reference then sees exactly what JAX sees.
  return structural_similarity(a.astype(np.float64), b.astype(np.float64), gaussian_weights=True, sigma=1.5,
                               use_sample_covariance=False, data_range=data_range, full=full,
                               channel_axis=-1 if a.ndim == 3 else None)


def _structured(rng: np.random.Generator, shape) -> np.ndarray:
  """Smooth gradients, a dark ellipse with a hard edge, stripes and a little noise: edges and flat areas."""
  h, w = shape[:2]
  yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
  img = 0.6 * xx + 0.3 * yy
  ellipse = ((yy - rng.uniform(0.3, 0.6)) / 0.2) ** 2 + ((xx - rng.uniform(0.3, 0.6)) / 0.25) ** 2 < 1
  img = np.where(ellipse, 0.05, img)
  img = img + 0.1 * np.sin(2 * np.pi * xx * rng.uniform(4, 10))
  img = ndimage.gaussian_filter(img, 0.7) + 0.01 * rng.standard_normal((h, w))
  if len(shape) == 3:
    img = np.stack([img * (1.0 - 0.2 * c) for c in range(shape[2])], -1)
  return np.clip(img, 0, 1).astype(np.float32)


def _pairs(shape, seed=0):
  rng = np.random.default_rng(seed)
  a_rand, b_rand = rng.random(shape, np.float32), rng.random(shape, np.float32)
  a_struct = _structured(rng, shape)
  noisy = np.clip(a_struct + 0.05 * rng.standard_normal(shape), 0, 1).astype(np.float32)
  shifted = np.roll(a_struct, 2, axis=1)
  bright = (0.9 + 0.002 * rng.random(shape)).astype(np.float32)  # float32 cancellation in E[x^2]-E[x]^2
  return {"random": (a_rand, b_rand), "noisy": (a_struct, noisy), "shifted": (a_struct, shifted),
          "structured_vs_random": (a_struct, b_rand), "bright_flat": (bright, (bright * 0.98).astype(np.float32))}


SHAPES = [(64, 85, 3), (40, 40, 3), (64, 85), (40, 40), (11, 13, 3)]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_matches_skimage(shape):
  errs = {}
  for name, (a, b) in _pairs(shape).items():
    errs[name] = abs(float(ssim(a, b)) - _reference(a, b))
  assert max(errs.values()) < TOL, errs


def test_map_matches_skimage_full_and_crop_mean():
  a, b = _pairs((64, 85, 3))["noisy"]
  ref_mean, ref_map = _reference(a, b, full=True)
  s = np.asarray(ssim_map(a, b))
  assert s.shape == a.shape
  np.testing.assert_allclose(s, ref_map, atol=TOL)
  assert abs(float(s[5:-5, 5:-5].mean()) - float(ssim(a, b))) < 1e-6
  assert abs(float(ssim(a, b)) - ref_mean) < TOL


def test_identical_is_one_and_symmetric():
  a, b = _pairs((64, 85, 3))["structured_vs_random"]
  assert abs(float(ssim(a, a)) - 1.0) < 1e-6
  assert abs(float(ssim(a, b)) - float(ssim(b, a))) < 1e-6


def test_data_range():
  a, b = _pairs((40, 40, 3))["noisy"]
  got = float(ssim(a * 255.0, b * 255.0, data_range=255.0))
  assert abs(got - _reference(a * 255.0, b * 255.0, data_range=255.0)) < TOL
  assert abs(got - float(ssim(a, b))) < 1e-4  # SSIM is scale-invariant once data_range follows


def test_filter_matches_scipy_reflect():
  x = np.random.default_rng(3).random((12, 9, 2)).astype(np.float32)
  ref = ndimage.gaussian_filter(x.astype(np.float64), (1.5, 1.5, 0), mode="reflect", truncate=3.5)
  np.testing.assert_allclose(np.asarray(gaussian_filter_hw(x)), ref, atol=1e-6)


def test_batch_and_matrix_agree_with_single_calls():
  rng = np.random.default_rng(1)
  a = np.stack([_structured(rng, (64, 85, 3)) for _ in range(4)])
  b = np.clip(a[:3] + 0.1 * rng.standard_normal(a[:3].shape), 0, 1).astype(np.float32)
  single = np.array([[float(ssim(a[i], b[j])) for j in range(3)] for i in range(4)])
  m = np.asarray(ssim_matrix(a, b))
  assert m.shape == (4, 3)
  np.testing.assert_allclose(m, single, atol=1e-6)
  np.testing.assert_allclose(np.asarray(ssim_batch(a[:3], b)), np.diag(single), atol=1e-6)
  np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(ssim))(a[:3], b)), np.diag(single), atol=1e-6)
  best, i, j = best_pair(a, b)
  assert (int(i), int(j)) == np.unravel_index(np.argmax(single), single.shape)
  assert abs(float(best) - single.max()) < 1e-6


def test_a_column_from_cached_moments_matches_skimage():
  # The planner's keyframe test: every view against view j, each view's own statistics filtered once.
  rng = np.random.default_rng(2)
  views = np.stack([_structured(rng, (64, 85, 3)) for _ in range(3)] +
                   [np.clip(_structured(rng, (64, 85, 3)) * 0.5 + 0.3, 0, 1).astype(np.float32)])
  moments = jax.jit(image_moments)(views)
  column = jax.jit(ssim_column)
  for j in range(len(views)):
    want = [_reference(views[i], views[j]) for i in range(len(views))]
    np.testing.assert_allclose(np.asarray(column(moments, j)), want, atol=TOL)


def test_jit_traced_data_range_and_errors():
  a, b = _pairs((40, 40, 3))["noisy"]
  f = jax.jit(lambda x, y, r: ssim(x, y, data_range=r))
  assert abs(float(f(a, b, jnp.float32(1.0))) - float(ssim(a, b))) < 1e-6
  with pytest.raises(ValueError):
    ssim(a, b[:, :30])
  with pytest.raises(ValueError):
    ssim(a[:10, :10], b[:10, :10])  # smaller than the 11-px window, as skimage refuses
  with pytest.raises(ValueError):
    ssim(a, b, win_size=10)


@settings(max_examples=8, deadline=None)
@given(h=st.integers(11, 30), w=st.integers(11, 30), channels=st.sampled_from([0, 1, 3]), seed=st.integers(0, 2**16))
def test_matches_skimage_on_random_shapes(h, w, channels, seed):
  shape = (h, w) if channels == 0 else (h, w, channels)
  rng = np.random.default_rng(seed)
  a = rng.random(shape, np.float32)
  b = np.clip(a + rng.uniform(0.01, 0.5) * rng.standard_normal(shape), 0, 1).astype(np.float32)
  assert abs(float(ssim(a, b)) - _reference(a, b)) < TOL
