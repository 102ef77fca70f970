"""Statistics for the closed-loop comparisons: paired two-sided t-tests by target, mean +- SD, tables.

The paper pairs trajectories by anatomical target (every method flew the same planned routes) and reports
two-sided paired Student's t-tests, P < 0.05 significant, values as mean +- SD. scipy is a dev dependency
only, so the t distribution is computed here: the two-sided p of a t statistic with df degrees of freedom is
the regularized incomplete beta I_x(df/2, 1/2) at x = df / (df + t^2), evaluated by its continued fraction
(modified Lentz). The tests check this against scipy.stats.ttest_rel.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from broncho_jax.eval import metrics as metrics_lib

_CF_MAX_TERMS = 500
_CF_EPS = 1e-15
_TINY = 1e-300


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
  """The continued fraction of I_x(a, b) (Numerical Recipes' betacf), by the modified Lentz method."""
  qab, qap, qam = a + b, a + 1.0, a - 1.0
  c, d = 1.0, 1.0 - qab * x / qap
  d = 1.0 / (d if abs(d) > _TINY else _TINY)
  h = d
  for m in range(1, _CF_MAX_TERMS + 1):
    m2 = 2 * m
    for num in (m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
      d = 1.0 + num * d
      d = 1.0 / (d if abs(d) > _TINY else _TINY)
      c = 1.0 + num / c
      c = c if abs(c) > _TINY else _TINY
      h *= d * c
    if abs(d * c - 1.0) < _CF_EPS:
      return h
  raise ArithmeticError(f"incomplete beta continued fraction did not converge (a={a}, b={b}, x={x})")


def betainc(a: float, b: float, x: float) -> float:
  """Regularized incomplete beta I_x(a, b) for a, b > 0, 0 <= x <= 1."""
  if a <= 0 or b <= 0:
    raise ValueError(f"betainc needs a, b > 0, got a={a}, b={b}")
  if not 0.0 <= x <= 1.0:
    raise ValueError(f"betainc needs 0 <= x <= 1, got {x}")
  return _betainc(a, b, x, 1.0 - x)


def _betainc(a: float, b: float, x: float, y: float) -> float:
  """I_x(a, b) given x and y = 1 - x separately, so a caller can pass an accurate y when x is near 1."""
  if x <= 0.0 or y <= 0.0:
    return 0.0 if x <= 0.0 else 1.0
  log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log(y)
  front = math.exp(log_front)
  # The fraction converges fast for x < (a+1)/(a+b+2); past it, use the symmetry I_x(a,b) = 1 - I_{1-x}(b,a).
  if x < (a + 1.0) / (a + b + 2.0):
    return front * _beta_continued_fraction(a, b, x) / a
  return 1.0 - front * _beta_continued_fraction(b, a, y) / b


def t_sf_two_sided(t: float, df: float) -> float:
  """P(|T| >= |t|) for Student's t with df degrees of freedom."""
  if df <= 0:
    raise ValueError(f"degrees of freedom must be > 0, got {df}")
  if math.isnan(t):
    return math.nan
  if math.isinf(t):
    return 0.0
  # x = df/(df+t^2) rounds to 1 for tiny t; 1 - x = t^2/(df+t^2) is passed exactly instead.
  return _betainc(df / 2.0, 0.5, df / (df + t * t), t * t / (df + t * t))


def t_cdf(t: float, df: float) -> float:
  """P(T <= t) for Student's t with df degrees of freedom."""
  half = 0.5 * t_sf_two_sided(t, df)
  return 1.0 - half if t > 0 else half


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
  d = a - b
  n = int(d.size)
  mean, sd = float(d.mean()), float(d.std(ddof=1))
  if sd == 0.0:
    # No spread in the differences: identical samples say nothing (NaN, as scipy); a constant shift is certain.
    t = math.nan if mean == 0.0 else math.copysign(math.inf, mean)
  else:
    t = mean / (sd / math.sqrt(n))
  return PairedTTest(t=t, p=t_sf_two_sided(t, n - 1), df=n - 1, n=n, mean_diff=mean)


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


def _jsonable(x):
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.ndarray):
    return _jsonable(x.tolist())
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
    json.dump(_jsonable(obj), f, indent=2, allow_nan=False)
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
