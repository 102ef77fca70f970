"""Closed-loop metrics against hand-worked trials, scikit-image's SSIM and the standard library's stdev."""
import statistics

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from broncho_jax.actions import Action as A
from broncho_jax.eval import metrics

F, B, L, R, U, D, S = A.FORWARD, A.BACKWARD, A.LEFT, A.RIGHT, A.UP, A.DOWN, A.SWITCH


def _rec(**kw):
  base = dict(target="RB1", method="ours", success=True, max_generation=3, actions=[F, F, S])
  base.update(kw)
  return metrics.TrialRecord(**base)


def test_counts_time_and_rates_hand_worked():
  # 9 commands, one of them the switch: 8 motions x 3 s dwell + 0.5 s compute + 40 s LLM = 64.5 s.
  r = _rec(actions=[F, F, L, R, U, S, B, D, F], dwell_s=3.0, compute_s=0.5, llm_wait_s=40.0)
  m = metrics.trial_metrics(r)
  assert m["action_count"] == 9
  assert m["procedure_time_s"] == pytest.approx(64.5)
  assert m["lateral_adjustment_per_min"] == pytest.approx(4 / (64.5 / 60))   # L, R, U, D
  assert m["forward_progression_per_min"] == pytest.approx(3 / (64.5 / 60))  # three forwards
  assert m["success"] == 1.0 and m["max_generation"] == 3.0
  assert m["ssim"] is None and m["endpoint_distance_mm"] is None and m["nodule_distance_mm"] is None


def test_measured_time_wins_and_zero_time_has_no_rate():
  assert metrics.trial_metrics(_rec(procedure_time_s=120.0, compute_s=9.0))["procedure_time_s"] == 120.0
  m = metrics.trial_metrics(_rec(dwell_s=0.0))   # simulation-time run: no clock, no rate
  assert m["procedure_time_s"] == 0.0 and m["lateral_adjustment_per_min"] is None


def test_distances():
  r = _rec(endpoint_mm=[1.0, 2.0, 2.0], expert_endpoint_mm=[4.0, 6.0, 2.0], nodule_mm=[0.0, 0.0, 0.0])
  m = metrics.trial_metrics(r)
  assert m["endpoint_distance_mm"] == pytest.approx(5.0)
  assert m["nodule_distance_mm"] == pytest.approx(3.0)


def _sk(a, b):
  return structural_similarity(a.astype(np.float64) / 255, b.astype(np.float64) / 255, gaussian_weights=True,
                               sigma=1.5, use_sample_covariance=False, channel_axis=-1, data_range=1.0)


def test_ssim_best_pair_matches_skimage_within_window():
  rng = np.random.default_rng(0)
  run = rng.integers(0, 256, (6, 16, 16, 3), dtype=np.uint8)
  expert = rng.integers(0, 256, (5, 16, 16, 3), dtype=np.uint8)
  expert[3] = np.clip(run[4].astype(int) + rng.integers(-20, 20, run[4].shape), 0, 255).astype(np.uint8)
  value, i, j = metrics.ssim_best_pair(run, expert, window=3)
  ref = {(a, b): _sk(run[a], expert[b]) for a in range(3, 6) for b in range(2, 5)}
  best = max(ref, key=ref.get)
  assert (i, j) == best == (4, 3)
  assert value == pytest.approx(ref[best], abs=1e-4)


def test_ssim_only_searches_the_final_30_frames():
  rng = np.random.default_rng(1)
  run = rng.integers(0, 256, (35, 16, 16, 3), dtype=np.uint8)
  expert = rng.integers(0, 256, (31, 16, 16, 3), dtype=np.uint8)
  expert[0] = run[2]   # a perfect match, but both frames lie before the final 30
  value, i, j = metrics.ssim_best_pair(run, expert)
  assert value < 0.5 and i >= 5 and j >= 1
  expert[-1] = run[-1]
  assert metrics.trial_metrics(_rec(frames=run, expert_frames=expert))["ssim"] == pytest.approx(1.0, abs=1e-5)


def test_aggregate_mean_and_sample_sd():
  times = [100.0, 130.0, 175.0]
  recs = [_rec(method="ours", target=f"T{i}", procedure_time_s=t, success=i != 1, max_generation=g)
          for i, (t, g) in enumerate(zip(times, [4, 6, 7]))]
  recs.append(_rec(method="vint", target="T0", procedure_time_s=50.0, max_generation=2))
  agg = metrics.aggregate(recs)
  ours = agg["ours"]
  assert ours["procedure_time_s"]["mean"] == pytest.approx(statistics.mean(times))
  assert ours["procedure_time_s"]["sd"] == pytest.approx(statistics.stdev(times))
  assert ours["success"]["mean"] == pytest.approx(2 / 3) and ours["success"]["n"] == 3
  assert ours["ssim"] == {"mean": None, "sd": None, "n": 0}
  assert agg["vint"]["max_generation"] == {"mean": 2.0, "sd": None, "n": 1}


def test_generation_frequency_and_success_by_generation_hand_worked():
  recs = [_rec(target="a", max_generation=3, target_generation=3),
          _rec(target="b", max_generation=2, target_generation=5, success=False),
          _rec(target="c", max_generation=5, target_generation=5)]
  freq = metrics.generation_frequency(recs)["ours"]
  assert freq["count"] == [3, 3, 3, 2, 1, 1] and freq["n"] == 3
  table = metrics.success_by_generation(recs)["ours"]
  assert table["generation"] == [0, 1, 2, 3, 4, 5]
  assert table["n"] == [3, 3, 3, 3, 2, 2]
  assert table["reached"] == [3, 3, 3, 2, 1, 1]
  assert table["rate"][3] == pytest.approx(2 / 3)


def test_bad_records_are_refused():
  with pytest.raises(ValueError, match="actions"):
    _rec(actions=[0, 7])
  with pytest.raises(ValueError, match="endpoint_mm"):
    _rec(endpoint_mm=[1.0, 2.0])
  with pytest.raises(ValueError, match="unknown trial record fields"):
    metrics.record_from_dict({"target": "RB1", "method": "x", "success": True, "max_generation": 1,
                              "actions": [], "speed": 3})
  with pytest.raises(ValueError, match="same image size|non-empty"):
    metrics.ssim_best_pair(np.zeros((2, 16, 16, 3), np.uint8), np.zeros((2, 16, 18, 3), np.uint8))


def test_adapters_closed_loop_result_and_expert_attachment():
  from broncho_jax.eval.closed_loop import TrialResult
  res = TrialResult(target="LB10", success=False, wrong_branch=True, max_generation=4, terminal_generation=6,
                    actions=3, endpoint=np.zeros(3), expert_endpoint=np.array([0.0, 0.0, 6.0]),
                    action_log=np.array([F, L, S], np.int32))
  rec = metrics.record_from_trial(res, "ours", dwell_s=0.0)
  m = metrics.trial_metrics(rec)
  assert m["action_count"] == 3 and m["endpoint_distance_mm"] == pytest.approx(6.0)
  assert rec.target_generation == 6 and not rec.success
  frames = np.full((2, 16, 16, 3), 90, np.uint8)
  expert = _rec(method="expert", target="LB10", frames=frames, endpoint_mm=[0.0, 3.0, 4.0])
  ours = _rec(method="ours", target="LB10", frames=frames, endpoint_mm=[0.0, 0.0, 0.0])
  attached = metrics.attach_expert([expert, ours])
  assert attached[0] is expert
  assert metrics.trial_metrics(attached[1])["endpoint_distance_mm"] == pytest.approx(5.0)
  assert metrics.trial_metrics(attached[1])["ssim"] == pytest.approx(1.0, abs=1e-5)
