"""Paired t-tests and the t distribution against scipy; pairing by target and seed; table writers."""
import json
import math

import numpy as np
import pytest
import scipy.stats

from broncho_jax.eval import metrics, stats


def test_paired_t_test_golden_value():
  """A hand-worked case: differences 1..5 have mean 3 and SD sqrt(2.5), so t = 3 / (sqrt(2.5) / sqrt(5)) =
  3 sqrt(2) and, with 4 degrees of freedom, two-sided P = 0.013236 (t tables)."""
  res = stats.paired_t_test([2.0, 4.0, 6.0, 8.0, 10.0], [1.0, 2.0, 3.0, 4.0, 5.0])
  assert res.t == pytest.approx(3 * math.sqrt(2), rel=1e-12) and res.df == 4 and res.mean_diff == 3.0
  assert res.p == pytest.approx(0.0132356, abs=2e-7)
  flipped = stats.paired_t_test([1.0, 2.0, 3.0, 4.0, 5.0], [2.0, 4.0, 6.0, 8.0, 10.0])
  assert flipped.t == pytest.approx(-res.t) and flipped.p == pytest.approx(res.p)


def test_paired_t_test_matches_scipy_ttest_rel():
  rng = np.random.default_rng(1)
  for n in (2, 3, 5, 7, 17, 59):
    a = rng.normal(300, 60, n)
    b = a + rng.normal(rng.uniform(-40, 40), 25, n)
    ours, ref = stats.paired_t_test(a, b), scipy.stats.ttest_rel(a, b)
    assert ours.t == pytest.approx(ref.statistic, rel=1e-12)
    assert ours.p == pytest.approx(ref.pvalue, rel=1e-9)
    assert ours.df == ref.df == n - 1


@pytest.mark.filterwarnings("ignore:Precision loss")
def test_paired_t_test_degenerate_cases_follow_scipy():
  shifted = stats.paired_t_test([1.0, 2.0, 3.0], [0.0, 1.0, 2.0])
  ref = scipy.stats.ttest_rel([1.0, 2.0, 3.0], [0.0, 1.0, 2.0])
  assert shifted.t == ref.statistic == math.inf and shifted.p == ref.pvalue == 0.0
  same = stats.paired_t_test([1.0, 2.0], [1.0, 2.0])
  assert math.isnan(same.t) and math.isnan(same.p)
  with pytest.raises(ValueError, match="at least 2"):
    stats.paired_t_test([1.0], [2.0])
  with pytest.raises(ValueError, match="differ in length"):
    stats.paired_t_test([1.0, 2.0], [2.0])
  with pytest.raises(ValueError, match="NaN"):
    stats.paired_t_test([1.0, np.nan], [2.0, 3.0])


def _row(method, target, seed, value):
  return {"method": method, "target": target, "seed": seed, "condition": "", "procedure_time_s": value}


def test_compare_pairs_by_target_and_seed():
  rng = np.random.default_rng(2)
  targets = [f"T{i}" for i in range(7)]
  ours = dict(zip(targets, rng.normal(417, 75, 7)))
  senior = dict(zip(targets, rng.normal(177, 52, 7)))
  # Rows in another order per method, one trial with no partner on each side.
  rows = [_row("ours", t, 0, ours[t]) for t in targets] + [_row("ours", "extra", 0, 1.0)]
  rows += [_row("senior", t, 0, senior[t]) for t in reversed(targets)] + [_row("senior", "T0", 9, 5.0)]
  c = stats.compare(rows, "procedure_time_s", "ours", "senior")
  ref = scipy.stats.ttest_rel([ours[t] for t in targets], [senior[t] for t in targets])
  assert c["n_pairs"] == 7 and c["unmatched"] == 2
  assert c["t"] == pytest.approx(ref.statistic, rel=1e-12) and c["p"] == pytest.approx(ref.pvalue, rel=1e-9)
  assert c["a_stats"]["mean"] == pytest.approx(np.mean(list(ours.values())))


def test_compare_refuses_ambiguous_pairs_unless_averaged():
  rows = [_row("ours", "T0", 0, 1.0), _row("ours", "T0", 1, 3.0), _row("ours", "T1", 0, 5.0),
          _row("expert", "T0", 0, 1.5), _row("expert", "T1", 0, 2.0)]
  with pytest.raises(ValueError, match="pairing key"):
    stats.compare(rows, "procedure_time_s", "ours", "expert", pair_on=("target",))
  c = stats.compare(rows, "procedure_time_s", "ours", "expert", pair_on=("target",), reduce="mean")
  ref = scipy.stats.ttest_rel([2.0, 5.0], [1.5, 2.0])
  assert c["n_pairs"] == 2 and c["t"] == pytest.approx(ref.statistic)


def test_formatting():
  assert stats.format_mean_sd(5.531, 1.549) == "5.53 ± 1.55"
  assert stats.format_mean_sd(0.8412, 0.0661, 3) == "0.841 ± 0.066"
  assert stats.format_mean_sd(4.0, None) == "4.00" and stats.format_mean_sd(None, None) == "n/a"
  assert stats.format_p(0.0161) == "P = 0.016" and stats.format_p(1e-5) == "P < 0.001"
  table = stats.markdown_table(["a", "b"], [[1, "x|y"]])
  assert table.splitlines() == ["| a | b |", "|---|---|", "| 1 | x\\|y |"]


def test_write_report_is_strict_json_and_markdown(tmp_path):
  recs = []
  for i, t in enumerate(["RB1", "RB2", "LB10"]):
    recs.append(metrics.TrialRecord(target=t, method="ours", success=True, max_generation=5 + i,
                                    actions=[0] * (10 + i), procedure_time_s=400.0 + 10 * i * i))
    recs.append(metrics.TrialRecord(target=t, method="expert", success=True, max_generation=5 + i,
                                    actions=[0] * 9, procedure_time_s=180.0))
  report = stats.write_report(recs, str(tmp_path), reference="ours")
  loaded = json.loads((tmp_path / "closed_loop.json").read_text())   # no NaN anywhere
  assert loaded["aggregate"]["ours"]["action_count"]["mean"] == pytest.approx(11.0)
  # max_generation is identical per pair: t is undefined and is written as null, not NaN.
  gen = next(c for c in loaded["comparisons"] if c["metric"] == "max_generation")
  assert gen["t"] is None and gen["n_pairs"] == 3
  time = next(c for c in report["comparisons"] if c["metric"] == "procedure_time_s")
  assert time["p"] == pytest.approx(scipy.stats.ttest_rel([400.0, 410.0, 440.0], [180.0] * 3).pvalue)
  md = (tmp_path / "closed_loop.md").read_text()
  assert "| ours | 3 |" in md and "procedure_time_s" in md and "P = " in md
