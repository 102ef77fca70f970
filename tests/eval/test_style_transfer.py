"""Style-transfer quality metrics against scikit-image, the grid PNG, and the unpaired frame pipeline."""
import cv2
import numpy as np
import pytest
from skimage.metrics import structural_similarity

from broncho_jax.eval import style_transfer as ste
from broncho_jax.metrics import image as image_metrics
from data_pipeline import synthesis
from data_pipeline import schema, unpaired_input


def _frames(seed, n=5):
  return np.random.default_rng(seed).integers(0, 256, (n,) + schema.IMAGE_SHAPE, dtype=np.uint8)


def _skimage_ssim(a, b):
  return structural_similarity(a / 255.0, b / 255.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                               data_range=1.0, channel_axis=-1)


def test_quality_metrics_match_scikit_image_and_sign_the_gain():
  virtual = _frames(0)
  real = _frames(1)
  # "translated" = the virtual frame plus mild noise: closer than the unrelated real frame by construction.
  noise = np.random.default_rng(2).integers(-8, 9, virtual.shape)
  translated = np.clip(virtual.astype(int) + noise, 0, 255).astype(np.uint8)
  res = image_metrics.quality_metrics(real, translated, virtual)
  ref_tr = np.mean([_skimage_ssim(t, v) for t, v in zip(translated, virtual)])
  ref_raw = np.mean([_skimage_ssim(r, v) for r, v in zip(real, virtual)])
  assert res["ssim_translated"] == pytest.approx(ref_tr, abs=1e-4)
  assert res["ssim_raw"] == pytest.approx(ref_raw, abs=1e-4)
  assert res["ssim_gain"] > 0 and res["ssim_win_rate"] == 1.0 and res["n"] == 5
  with pytest.raises(ValueError, match="shapes differ"):
    image_metrics.quality_metrics(real, translated[:3], virtual)


def test_translate_all_pads_the_last_batch_and_keeps_order():
  images = _frames(3, n=7)
  seen = []

  def translate(batch):
    seen.append(len(batch))
    return 255 - batch

  out = synthesis.translate_all(translate, images, batch_size=3, progress=False)
  np.testing.assert_array_equal(out, 255 - images)
  assert seen == [3, 3, 3]  # one compiled shape


def test_grid_has_three_rows_of_frames(tmp_path):
  a, b, c = _frames(4, 3), _frames(5, 3), _frames(6, 3)
  path = ste.save_grid(str(tmp_path / "grid.png"), a, b, c, n=3, zoom=1)
  img = cv2.imread(path)
  assert img.shape[0] == 3 * schema.IMAGE_SHAPE[0] and img.shape[1] > 3 * schema.IMAGE_SHAPE[1]


def test_unpaired_pipeline_pairs_every_real_frame_with_a_virtual_one_and_resumes():
  real, virtual = _frames(7, 6), _frames(8, 4)
  cfg = unpaired_input.default_config()
  cfg.batch_size, cfg.flip = 2, False
  it = iter(unpaired_input.make_pipeline(cfg, real=real, virtual=virtual))
  batches = [next(it) for _ in range(3)]
  seen_real = np.concatenate([b["real"] for b in batches])
  # One epoch of real frames in some order, each virtual frame one of the virtual pile.
  assert sorted(map(bytes, seen_real)) == sorted(map(bytes, real))
  assert all(any((v == w).all() for w in virtual) for b in batches for v in b["virtual"])
  state = it.get_state()
  expected = next(it)
  it2 = iter(unpaired_input.make_pipeline(cfg, real=real, virtual=virtual))
  it2.set_state(state)
  resumed = next(it2)
  np.testing.assert_array_equal(resumed["real"], expected["real"])
  np.testing.assert_array_equal(resumed["virtual"], expected["virtual"])


def test_unpaired_components_are_checked():
  with pytest.raises(ValueError, match="is a pose: set render"):
    unpaired_input.load_frames([{"path": "/x", "field": "observation/pose"}], "all", 0.1)
  with pytest.raises(ValueError, match="no dataset path"):
    unpaired_input.load_frames([{"path": "", "field": "pre/image"}], "all", 0.1)
  with pytest.raises(ValueError, match="cannot rebuild the tree"):
    unpaired_input.world_for_tree("lung-7")
