"""Image-space artifacts: contracts (shape, dtype, range, determinism, jit/vmap) and the physics they promise
(the lens film stays on the lens, a big bubble hides the target lumen, calibration reaches SSIM 0.59)."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from skimage.transform import resize

from broncho_jax.sim import artifacts as A
from broncho_jax.metrics.ssim import ssim_batch
from broncho_jax.constants import FRAME_HW

H, W = FRAME_HW


def synthetic_endoscopy(rng: np.random.Generator, h: int = H, w: int = W):
  """A bright textured wall (multi-scale mucosa, vessels, specular spots) with a dark elliptical lumen under a
  headlight, vignetted. Returns (image float32 HxWx3, lumen centre (x, y) in pixel coords, lumen radius map)."""
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)

  def field(cells):
    return resize(rng.standard_normal((cells, max(2, round(cells * w / h)))), (h, w), order=3, mode="reflect")

  texture = sum(field(c) / (1 + i) for i, c in enumerate((4, 8, 16, 32)))
  cy, cx = rng.uniform(0.3, 0.7) * h, rng.uniform(0.3, 0.7) * w
  ay, ax = rng.uniform(0.12, 0.22) * h, rng.uniform(0.12, 0.22) * w
  r = np.sqrt(((yy - cy) / ay) ** 2 + ((xx - cx) / ax) ** 2)
  light = np.clip(1.0 - np.exp(-0.8 * np.maximum(r - 0.9, 0.0)), 0.0, 1.0) ** 0.8
  vessels = np.exp(-(field(10) * 6.0) ** 2)
  img = np.array([0.86, 0.48, 0.42]) * (1.0 + 0.22 * texture)[..., None]
  img = img * (1.0 - vessels[..., None] * np.array([0.35, 0.6, 0.6])) * light[..., None]
  for _ in range(3):
    sy, sx, sr = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.8, 2.0)
    img = img + 0.6 * np.exp(-((yy - sy) ** 2 + (xx - sx) ** 2) / (2 * sr**2))[..., None]
  vignette = 1.0 - 0.3 * (((yy - h / 2) / (h / 2)) ** 2 + ((xx - w / 2) / (w / 2)) ** 2)
  img = img * vignette[..., None] + 0.008 * rng.standard_normal(img.shape)
  return np.clip(img, 0.0, 1.0).astype(np.float32), (cx + 0.5, cy + 0.5), r


@functools.lru_cache(maxsize=None)
def _scenes(n: int = 16):
  rng = np.random.default_rng(0)
  out = [synthetic_endoscopy(rng) for _ in range(n)]
  return np.stack([o[0] for o in out]), np.array([o[1] for o in out], np.float32), np.stack([o[2] for o in out])


ALL_ON = A.ArtifactConfig(lens_contamination=True, mucus=True, bubbles=True, motion_blur=True, sensor_noise=True,
                          blood=True, motion_params=A.MotionBlurParams(length_px=4.0, angle_deg=30.0, zoom=0.05))
_batched = jax.jit(jax.vmap(A.apply_artifacts, in_axes=(0, 0, None)))
_lens_batched = jax.jit(jax.vmap(A.lens_contamination, in_axes=(0, 0, None)))


def test_contract_shape_dtype_range_determinism_and_strength():
  imgs, _, _ = _scenes()
  keys = jax.random.split(jax.random.key(0), 8)
  out = np.asarray(_batched(imgs[:8], keys, ALL_ON))
  assert out.shape == imgs[:8].shape and out.dtype == np.float32
  assert out.min() >= 0.0 and out.max() <= 1.0 and np.isfinite(out).all()
  np.testing.assert_array_equal(out, np.asarray(_batched(imgs[:8], keys, ALL_ON)))
  other = np.asarray(_batched(imgs[:8], jax.random.split(jax.random.key(1), 8), ALL_ON))
  assert np.abs(out - other).mean() > 0.01
  assert float(jnp.mean(ssim_batch(out, imgs[:8]))) < 0.6  # everything on at once is a hard view


@pytest.mark.parametrize("fn, params", [
    (A.lens_contamination, A.LensParams()), (A.mucus, A.MucusParams()), (A.bubbles, A.BubbleParams()),
    (A.motion_blur, A.MotionBlurParams(length_px=5.0, angle_deg=45.0)), (A.sensor_noise, A.NoiseParams()),
    (A.blood_tint, A.BloodParams())], ids=lambda x: getattr(x, "__name__", ""))
def test_each_artifact_contract(fn, params):
  img = _scenes()[0][0]
  key = jax.random.key(7)
  out = np.asarray(fn(img, key, params))
  assert out.shape == img.shape and out.dtype == np.float32 and 0.0 <= out.min() and out.max() <= 1.0
  np.testing.assert_array_equal(out, np.asarray(fn(img, key, params)))
  assert np.abs(out - img).mean() > 1e-3  # it does something
  if fn is not A.motion_blur:  # the motion, not the key, sets a motion blur
    assert np.abs(out - np.asarray(fn(img, jax.random.key(8), params))).max() > 1e-3


def test_off_and_zero_strength_are_identity():
  img = _scenes()[0][0]
  key = jax.random.key(0)
  np.testing.assert_array_equal(np.asarray(A.apply_artifacts(img, key, A.ArtifactConfig())), img)
  np.testing.assert_allclose(np.asarray(A.lens_contamination(img, key, A.LensParams(strength=0.0))), img, atol=1e-6)
  np.testing.assert_allclose(np.asarray(A.motion_blur(img, key, A.MotionBlurParams(length_px=0.0))), img, atol=1e-6)
  np.testing.assert_allclose(np.asarray(A.mucus(img, key, A.MucusParams(strength=0.0))), img, atol=1e-6)


def test_calibration_reaches_target_with_lumens_visible():
  imgs, _, radius = _scenes()
  key = jax.random.key(42)
  strength = A.calibrate_lens_strength(imgs, key, target=0.59)
  assert 0.05 < strength < 1.0
  keys = jax.random.split(key, len(imgs))
  params = A.LensParams(strength=strength)
  assert abs(float(A.mean_lens_ssim(imgs, keys, params)) - 0.59) < 0.05
  # SSIM falls monotonically with strength (what bisection relies on); strength is traced: no recompiles.
  curve = [float(A.mean_lens_ssim(imgs, keys, A.LensParams(strength=s))) for s in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)]
  assert abs(curve[0] - 1.0) < 1e-5 and np.all(np.diff(curve) < 0), curve
  # Lumens stay visible: their centres stay well darker than the wall around them.
  dirty = np.asarray(_lens_batched(imgs, keys, params))
  # vmap over images and keys is the same as one call per image.
  np.testing.assert_allclose(dirty[5], np.asarray(A.lens_contamination(imgs[5], keys[5], params)), atol=1e-5)
  dirty = dirty.mean(-1)
  lumen, wall = radius < 0.5, radius > 2.0
  ratio = np.array([d[lu].mean() / d[wa].mean() for d, lu, wa in zip(dirty, lumen, wall)])
  assert ratio.max() < 0.5, ratio


def test_film_is_attached_to_the_lens():
  key = jax.random.key(3)
  mask = np.asarray(A.lens_film_mask(key, H, W))
  assert mask.shape == (H, W) and 0.0 <= mask.min() and mask.max() <= 1.0 and mask.std() > 0.05
  np.testing.assert_array_equal(mask, np.asarray(A.lens_film_mask(key, H, W)))
  assert np.abs(mask - np.asarray(A.lens_film_mask(jax.random.key(4), H, W))).mean() > 0.05
  # Two frames of one episode: the same lens key gives the same dirt whatever the frame key or the scene.
  # On flat grey frames the output shows the film alone, so the patterns must match.
  params = A.LensParams()
  flat_a, flat_b = np.full((H, W, 3), 0.3, np.float32), np.full((H, W, 3), 0.6, np.float32)
  out_a = np.asarray(A.lens_contamination(flat_a, key, params)).mean(-1)
  out_b = np.asarray(A.lens_contamination(flat_b, key, params)).mean(-1)
  assert np.corrcoef(out_a.ravel(), out_b.ravel())[0, 1] > 0.95
  out_c = np.asarray(A.lens_contamination(flat_b, jax.random.key(5), params)).mean(-1)
  assert np.corrcoef(out_c.ravel(), out_b.ravel())[0, 1] < 0.8
  # apply_artifacts takes the episode's lens key as is: frame keys change nothing on the lens.
  img, cfg = _scenes()[0][0], A.ArtifactConfig(lens_contamination=True)
  first = np.asarray(A.apply_artifacts(img, jax.random.key(1), cfg, lens_key=key))
  np.testing.assert_array_equal(first, np.asarray(A.apply_artifacts(img, jax.random.key(2), cfg, lens_key=key)))
  np.testing.assert_allclose(first, np.asarray(A.lens_contamination(img, key, params)), atol=1e-6)


def test_big_bubble_occludes_the_target_lumen():
  imgs, centres, radius = _scenes()
  params = A.BubbleParams(count=0)  # the big bubble alone, so everything away from it must stay untouched
  keys = jax.random.split(jax.random.key(0), 4)
  out = np.asarray(jax.vmap(lambda i, k, c: A.bubbles(i, k, params, c))(imgs[:4], keys, centres[:4]))
  yy, xx = np.mgrid[0:H, 0:W] + 0.5
  big_r = params.big_radius * min(H, W)
  for i in range(4):
    d = np.hypot(xx - centres[i, 0], yy - centres[i, 1])
    lumen = radius[i] < 0.5
    assert np.abs(out[i] - imgs[i])[lumen].mean() > 0.3  # the dark lumen is hidden behind a bright film
    np.testing.assert_allclose(out[i][d > 1.6 * big_r], imgs[i][d > 1.6 * big_r], atol=1e-3)


def test_motion_blur_follows_direction_and_action():
  # Vertical stripes (varying along x): a horizontal sweep washes them out, a vertical one leaves them.
  stripes = np.repeat(np.tile(np.array([0.2, 0.2, 0.8, 0.8], np.float32), W // 4 + 1)[None, :W, None], H, 0)
  stripes = np.repeat(stripes, 3, -1)
  key = jax.random.key(0)
  horizontal = np.asarray(A.motion_blur(stripes, key, A.MotionBlurParams(length_px=4.0, angle_deg=0.0)))
  vertical = np.asarray(A.motion_blur(stripes, key, A.MotionBlurParams(length_px=4.0, angle_deg=90.0)))
  assert horizontal[10:-10, 10:-10].std() < 0.5 * stripes.std()
  np.testing.assert_allclose(vertical[10:-10], stripes[10:-10], atol=1e-5)
  left, up, switch, fwd = (A.motion_for_action(a) for a in (2, 4, 6, 0))
  assert float(left.length_px) > 0 and float(left.angle_deg) == 0.0 and float(up.angle_deg) == 90.0
  assert float(switch.length_px) == 0.0 and float(switch.zoom) == 0.0 and float(fwd.zoom) > 0.0
  # Traceable in the action: one compiled blur for a batch of steps with different last actions.
  batch = jax.vmap(lambda a: A.motion_blur(stripes, key, A.motion_for_action(a)))(jnp.arange(7))
  np.testing.assert_allclose(np.asarray(batch[6]), stripes, atol=1e-6)


def test_mucus_is_whitish_and_count_configurable():
  img = _scenes()[0][0]
  key = jax.random.key(5)
  out = np.asarray(A.mucus(img, key, A.MucusParams(count=4, size_min=0.15, size_max=0.25)))
  changed = np.abs(out - img).max(-1) > 0.05
  assert changed.mean() > 0.05
  # Whitish: the blobs raise green and blue (the wall is red) more than red.
  gain = (out - img)[changed].mean(0)
  assert gain[1] > gain[0] and gain[2] > gain[0]
  np.testing.assert_array_equal(np.asarray(A.mucus(img, key, A.MucusParams(count=0))), img)


def test_params_are_traced_flags_static():
  """Changing strengths reuses the compiled function; only flags (and counts) recompile."""
  imgs, centres, _ = _scenes()
  keys = jax.random.split(jax.random.key(0), 4)
  f = jax.jit(jax.vmap(lambda i, k, c, cfg: A.apply_artifacts(i, k, cfg, target_xy=c), in_axes=(0, 0, 0, None)))
  cfg = A.ArtifactConfig(blood=True, bubbles=True)
  weak = dataclasses.replace(cfg, blood_params=A.BloodParams(strength=0.1), bubble_params=A.BubbleParams(strength=0.2))
  a, b = f(imgs[:4], keys, centres[:4], cfg), f(imgs[:4], keys, centres[:4], weak)
  assert f._cache_size() == 1 and float(jnp.abs(a - b).mean()) > 0.01
  f(imgs[:4], keys, centres[:4], dataclasses.replace(cfg, bubbles=False))
  assert f._cache_size() == 2
