"""The rollout-quality baselines and scores against independent references: scikit-image's SSIM, the
simulator's own frames after a bend (the shift baseline must predict them better than copying the last frame,
and better than the mirrored motion: a wrong sign or axis fails), and a hand-computed homography."""
import numpy as np
import pytest

from broncho_jax.actions import Action
from broncho_jax.eval import rollout_quality as rq
from broncho_jax.metrics import lpips as lpips_lib
from broncho_jax.sim import airway_gen, env as env_lib


def test_bend_coordinates_are_the_rotation_homography():
  # A 9 deg right bend: the centre pixel's ray in the new camera is the old camera's ray rotated by +9 deg
  # about y, so it lands fx * tan(9 deg) to the right of the principal point (hand-computed, no matrices).
  rows, cols = rq.source_coordinates(int(Action.RIGHT), 1, 64, 85)
  from broncho_jax.sim.camera import scaled_camera
  cam = scaled_camera(85, 64)
  j = int(round(cam.cx - 0.5)); i = int(round(cam.cy - 0.5))
  dx = (j + 0.5 - cam.cx) / cam.fx
  expect = cam.cx + cam.fx * np.tan(np.arctan(dx) + np.deg2rad(9.0)) - 0.5
  assert cols[i, j] == pytest.approx(expect, abs=0.05)
  # Forward zooms in about the principal point: a pixel right of it samples closer to it.
  _, cols_f = rq.source_coordinates(int(Action.FORWARD), 1, 64, 85)
  assert abs(cols_f[i, 80] - (cam.cx - 0.5)) < abs(80 - (cam.cx - 0.5))


@pytest.fixture(scope="module")
def bend_frames():
  env = env_lib.BronchoEnv(airway_gen.heldout_phantom())
  out = {}
  for a in (Action.LEFT, Action.RIGHT, Action.UP, Action.DOWN):
    env.reset("RB1", seed=0)
    for _ in range(4):
      env.step(Action.FORWARD)
    first = env.render_current()
    env.step(a)
    out[int(a)] = (first, env.render_current())
  return out


@pytest.mark.parametrize("action,mirror", [(Action.LEFT, Action.RIGHT), (Action.RIGHT, Action.LEFT),
                                          (Action.UP, Action.DOWN), (Action.DOWN, Action.UP)])
def test_shift_last_predicts_the_simulators_bend(bend_frames, action, mirror):
  first, after = bend_frames[int(action)]
  truth = after.astype(np.float32) / 255.0
  err = lambda p: float(np.mean(np.abs(p - truth)))  # noqa: E731
  shifted = rq.shift_last(first, int(action), 1)[0]
  assert err(shifted) < err(first.astype(np.float32) / 255.0)
  assert err(shifted) < err(rq.shift_last(first, int(mirror), 1)[0])


def test_frame_scores_match_references():
  from skimage.metrics import structural_similarity
  rng = np.random.default_rng(0)
  true = rng.uniform(0, 1, (2, 3, 64, 85, 3)).astype(np.float32)
  pred = np.clip(true + rng.normal(0, 0.1, true.shape), 0, 1).astype(np.float32)
  s = rq.frame_scores(lpips_lib.load_lpips("alex"), pred, true)
  assert s["psnr"].shape == s["ssim"].shape == s["lpips"].shape == (2, 3)
  mse = np.mean((pred[1, 2] - true[1, 2]) ** 2)
  assert s["psnr"][1, 2] == pytest.approx(10 * np.log10(1 / mse), rel=1e-4)
  ref = structural_similarity(true[0, 1], pred[0, 1], channel_axis=-1, data_range=1.0, gaussian_weights=True,
                              sigma=1.5, use_sample_covariance=False)
  assert s["ssim"][0, 1] == pytest.approx(ref, abs=1e-4)
  same = rq.frame_scores(lpips_lib.load_lpips("alex"), true, true)
  assert np.allclose(same["lpips"], 0, atol=1e-5) and np.all(s["lpips"] > 0.01)


def test_summarize_splits_by_horizon_and_action():
  scores = {m: np.arange(12, dtype=np.float64).reshape(6, 2) for m in rq.METRICS}
  out = rq.summarize(scores, rq.MOTIONS)
  assert out["psnr"] == pytest.approx(5.5)
  assert out["by_horizon"]["1"]["ssim"] == pytest.approx(5.0) and out["by_horizon"]["2"]["lpips"] == pytest.approx(6.0)
  assert out["by_action"]["left"]["psnr"] == pytest.approx(4.5) and set(out["by_action"]) == {
      "forward", "backward", "left", "right", "up", "down"}
