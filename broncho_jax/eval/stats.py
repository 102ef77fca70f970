"""Statistics for the closed-loop comparisons: paired two-sided t-tests by target, mean +- SD, tables.

The paper pairs trajectories by anatomical target (every method flew the same planned routes) and reports
two-sided paired Student's t-tests, P < 0.05 significant, values as mean +- SD. The test is the field's
reference, scipy.stats.ttest_rel; this module adds the checks a comparison table needs (equal lengths, at least
two pairs, finite values) and the pairing by target.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import scipy.stats

from broncho_jax.eval import metrics as metrics_lib

@dataclasses.dataclass
class PairedTTest:
  t: float
  p: float
  df: int
  n: int
  mean_diff: float


def paired_t_test(a: Sequence[float], b: Sequence[float]) -> PairedTTest:
  """Two-sided paired Student's t-test of a vs b (as scipy.stats.ttest_rel: t = mean(a-b) / (sd/sqrt(n)))."""
  a, b = np.asarray(a, np.float64).reshape(-1), np.asarray(b, np.float64).reshape(-1)
  if a.shape != b.shape:
    raise ValueError(f"paired samples differ in length: {a.size} vs {b.size}")
  if a.size < 2:
    raise ValueError(f"a paired t-test needs at least 2 pairs, got {a.size}")
  if not (np.isfinite(a).all() and np.isfinite(b).all()):
    raise ValueError("paired samples contain NaN or infinite values")
  n = int(a.size)
  with warnings.catch_warnings():
    # Zero spread of the differences: scipy returns t = +-inf (a constant shift) or NaN (identical samples)
    # and warns about precision loss; the table shows those values as they are.
    warnings.simplefilter("ignore", RuntimeWarning)
    res = scipy.stats.ttest_rel(a, b)
  return PairedTTest(t=float(res.statistic), p=float(res.pvalue), df=n - 1, n=n, mean_diff=float((a - b).mean()))


# ----------------------------------------------------------------------------------------------------------
# Comparisons between methods, paired by target


def _keyed(rows: Iterable[Mapping[str, Any]], metric: str, pair_on: Sequence[str], reduce: str | None
           ) -> dict[tuple, float]:
  grouped: dict[tuple, list[float]] = {}
  for r in rows:
    missing = [k for k in pair_on if k not in r]
    if missing:
      raise ValueError(f"trial row {r.get('method')}/{r.get('target')} has no pairing field(s) {missing}")
    if r.get(metric) is not None:
      grouped.setdefault(tuple(r[k] for k in pair_on), []).append(float(r[metric]))
  out = {}
  for key, values in grouped.items():
    if len(values) > 1 and reduce != "mean":
      raise ValueError(f"{len(values)} trials share the pairing key {dict(zip(pair_on, key))} for {metric!r}; "
                       "pair on more fields (e.g. seed) or pass reduce='mean' to average them per key")
    out[key] = float(np.mean(values))
  return out


def compare(rows: Iterable[Mapping[str, Any]], metric: str, method_a: str, method_b: str,
            pair_on: Sequence[str] = ("target", "seed"), reduce: str | None = None) -> dict[str, Any]:
  """Paired t-test of `metric` between two methods over trials matched on `pair_on` (rows from
  metrics.per_trial_rows). Trials without a partner are counted in `unmatched`, not used."""
  rows = list(rows)
  va = _keyed((r for r in rows if r["method"] == method_a), metric, pair_on, reduce)
  vb = _keyed((r for r in rows if r["method"] == method_b), metric, pair_on, reduce)
  keys = sorted(set(va) & set(vb), key=str)
  xa, xb = [va[k] for k in keys], [vb[k] for k in keys]
  out: dict[str, Any] = {"metric": metric, "a": method_a, "b": method_b, "n_pairs": len(keys),
                         "unmatched": len(set(va) ^ set(vb)), "a_stats": metrics_lib.mean_sd(xa),
                         "b_stats": metrics_lib.mean_sd(xb), "t": None, "p": None, "mean_diff": None}
  if len(keys) >= 2:
    res = paired_t_test(xa, xb)
    out.update(t=_finite_or_none(res.t), p=_finite_or_none(res.p), mean_diff=res.mean_diff, df=res.df)
  return out


def compare_all(rows: Iterable[Mapping[str, Any]], reference: str, others: Sequence[str] | None = None,
                metrics: Sequence[str] = metrics_lib.METRICS, **kwargs) -> list[dict[str, Any]]:
  """`compare` of `reference` against every other method (or `others`), for every metric with pairs."""
  rows = list(rows)
  methods = others if others is not None else sorted({r["method"] for r in rows} - {reference})
  return [compare(rows, m, reference, o, **kwargs) for o in methods for m in metrics]


def _finite_or_none(x: float) -> float | None:
  return None if x is None or math.isnan(x) else float(x)


# ----------------------------------------------------------------------------------------------------------
# Formatting and writers


def format_mean_sd(mean: float | None, sd: float | None, digits: int = 2) -> str:
  """'5.53 ± 1.55'; a missing SD (one trial) prints the mean alone; no data prints 'n/a'."""
  if mean is None:
    return "n/a"
  if sd is None:
    return f"{mean:.{digits}f}"
  return f"{mean:.{digits}f} ± {sd:.{digits}f}"


def format_p(p: float | None) -> str:
  if p is None:
    return "n/a"
  return "P < 0.001" if p < 1e-3 else f"P = {p:.3f}"


_DIGITS = {"success": 2, "max_generation": 2, "ssim": 3, "action_count": 1, "procedure_time_s": 1,
           "endpoint_distance_mm": 2, "nodule_distance_mm": 2, "lateral_adjustment_per_min": 2,
           "forward_progression_per_min": 2}


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
  def cell(x):
    return str(x).replace("|", "\\|")
  lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * len(header)]
  lines += ["| " + " | ".join(cell(x) for x in row) + " |" for row in rows]
  return "\n".join(lines) + "\n"


def aggregate_markdown(agg: Mapping[str, Mapping[str, Mapping]], metrics: Sequence[str] | None = None) -> str:
  """Groups as rows, metrics as columns, 'mean ± SD' cells (metrics no group has are dropped)."""
  metrics = [m for m in (metrics or metrics_lib.METRICS) if any(g[m]["n"] for g in agg.values())]
  rows = [[group, max(s[m]["n"] for m in metrics) if metrics else 0]
          + [format_mean_sd(s[m]["mean"], s[m]["sd"], _DIGITS.get(m, 3)) for m in metrics]
          for group, s in agg.items()]
  return markdown_table(["group", "n"] + list(metrics), rows)


def comparisons_markdown(comparisons: Sequence[Mapping[str, Any]]) -> str:
  rows = []
  for c in comparisons:
    if c["n_pairs"] == 0:
      continue
    d = _DIGITS.get(c["metric"], 3)
    rows.append([c["metric"], c["a"], c["b"], c["n_pairs"],
                 format_mean_sd(c["a_stats"]["mean"], c["a_stats"]["sd"], d),
                 format_mean_sd(c["b_stats"]["mean"], c["b_stats"]["sd"], d),
                 "n/a" if c["t"] is None else f"{c['t']:.3f}", format_p(c["p"])])
  return markdown_table(["metric", "a", "b", "pairs", "a mean ± SD", "b mean ± SD", "t", "P (two-sided)"], rows)


def jsonable(x):
  """Plain JSON values of nested dicts/lists/numpy scalars and arrays (non-finite floats -> None)."""
  if isinstance(x, dict):
    return {str(k): jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [jsonable(v) for v in x]
  if isinstance(x, np.ndarray):
    return jsonable(x.tolist())
  if isinstance(x, (np.floating, float)):
    return None if not math.isfinite(float(x)) else float(x)   # strict JSON has no NaN/Infinity
  if isinstance(x, np.integer):
    return int(x)
  if isinstance(x, np.bool_):
    return bool(x)
  return x


def write_json(path: str, obj: Any) -> str:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "w") as f:
    json.dump(jsonable(obj), f, indent=2, allow_nan=False)
  return path


def write_markdown(path: str, text: str) -> str:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "w") as f:
    f.write(text)
  return path


def write_report(records, outdir: str, reference: str | None = None, by: str | Sequence[str] = "method",
                 pair_on: Sequence[str] = ("target", "seed"), reduce: str | None = None) -> dict[str, Any]:
  """Per-trial rows, aggregates and (with a reference method) paired comparisons, as
  outdir/closed_loop.json and outdir/closed_loop.md. Returns the JSON's content."""
  rows = metrics_lib.as_rows(records)
  agg = metrics_lib.aggregate(rows, by=by)
  report: dict[str, Any] = {"aggregate": agg, "trials": rows,
                            "generation_frequency": metrics_lib.generation_frequency(rows, by=by),
                            "success_by_generation": metrics_lib.success_by_generation(rows, by=by)}
  md = "# Closed-loop evaluation\n\nmean ± SD (sample SD)\n\n" + aggregate_markdown(agg)
  if reference is not None:
    report["comparisons"] = compare_all(rows, reference, pair_on=pair_on, reduce=reduce)
    md += (f"\n## Paired t-tests against {reference} (pairs: {', '.join(pair_on)})\n\n"
           + comparisons_markdown(report["comparisons"]))
  write_json(os.path.join(outdir, "closed_loop.json"), report)
  write_markdown(os.path.join(outdir, "closed_loop.md"), md)
  return report
