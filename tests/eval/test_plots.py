"""Smoke test of the figure functions: every panel is written as a readable PNG from synthetic trials."""
import matplotlib.image
import numpy as np
import pytest

from broncho_jax.eval import metrics, plots


def _records():
  rng = np.random.default_rng(0)
  base = rng.integers(0, 256, (4, 16, 16, 3), dtype=np.uint8)
  recs = []
  for k, target in enumerate(["RB1", "RB4", "LB6", "LB10"]):
    for method, depth, n_actions in (("expert", 0, 120), ("ours", 0, 150), ("vint", 2, 90)):
      noise = rng.integers(-30 * (depth + 1), 30 * (depth + 1), base[k].shape)
      frames = np.clip(base[k][None].astype(int) + noise, 0, 255).astype(np.uint8)
      recs.append(metrics.TrialRecord(
          target=target, method=method, success=depth == 0, max_generation=5 + k - depth,
          target_generation=5 + k, actions=rng.integers(0, 7, n_actions), frames=frames,
          expert_frames=base[k][None], procedure_time_s=float(rng.uniform(150, 450)),
          endpoint_mm=rng.normal(0, 3, 3), expert_endpoint_mm=np.zeros(3)))
  return recs


def test_plot_all_writes_every_panel(tmp_path):
  paths = plots.plot_all(_records(), str(tmp_path / "figs"))
  assert set(paths) == {"generation_frequency", "max_generation", "time_and_actions", "ssim",
                        "success_by_generation", "behaviour"}
  for p in paths.values():
    image = matplotlib.image.imread(p)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    assert image[..., :3].std() > 0.01   # something was drawn, not a blank canvas


def test_single_panels_accept_rows_and_groupings(tmp_path):
  rows = metrics.per_trial_rows(_records())
  for r in rows:
    r["condition"] = "artifact" if r["target"] in ("RB1", "LB6") else "clean"
  out = plots.plot_ssim(rows, str(tmp_path / "ssim_by_condition.png"), by=("method", "condition"))
  assert matplotlib.image.imread(out).shape[0] > 100
  with pytest.raises(ValueError, match="no trials"):
    plots.plot_behaviour([], str(tmp_path / "empty.png"))
