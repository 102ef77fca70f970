"""The paper's closed-loop figures as PNGs, from trial records or the rows of metrics.per_trial_rows.

One function per panel (phantom Fig. E, H, F/G, J/K; ex vivo D; in vivo H); each writes one PNG and returns its
path. Figures are drawn on a bare `matplotlib.figure.Figure` (Agg canvas), never through pyplot, so nothing
here needs a display or changes the process-wide matplotlib backend that other code may rely on.
"""
from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from broncho_jax.eval import metrics as metrics_lib


def _rows(records) -> list[dict[str, Any]]:
  records = list(records)
  if not records:
    raise ValueError("no trials to plot")
  return metrics_lib.as_rows(records)


def _figure(width: float = 6.4, height: float = 4.0) -> Figure:
  fig = Figure(figsize=(width, height), dpi=110)
  FigureCanvasAgg(fig)
  return fig


def _save(fig: Figure, path: str) -> str:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.tight_layout()
  fig.savefig(path)
  return path


def _methods(rows: Sequence[Mapping[str, Any]], by: str) -> list[str]:
  seen: list[str] = []
  for r in rows:
    if str(r[by]) not in seen:
      seen.append(str(r[by]))
  return seen


def _jitter(n: int, seed: int) -> np.ndarray:
  return np.random.default_rng(seed).uniform(-0.12, 0.12, n)


def _strip_box(ax, groups: list[str], values: list[np.ndarray], ylabel: str) -> None:
  """Box plot with every trial drawn on top (small n: the points are the data)."""
  keep = [(g, v) for g, v in zip(groups, values) if v.size]
  if not keep:
    ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    return
  names, data = zip(*keep)
  ax.boxplot(list(data), positions=np.arange(len(data)), widths=0.5, showfliers=False)
  for i, v in enumerate(data):
    ax.scatter(i + _jitter(v.size, i), v, s=14, alpha=0.7, zorder=3)
  ax.set_xticks(np.arange(len(data)), names)
  ax.set_ylabel(ylabel)


def _values(rows, by: str, group: str, metric: str) -> np.ndarray:
  return np.asarray([r[metric] for r in rows if str(r[by]) == group and r[metric] is not None], np.float64)


def plot_generation_frequency(records, path: str, by: str = "method") -> str:
  """Phantom Fig. E: per method, the number of trajectories that reached at least each generation."""
  freq = metrics_lib.generation_frequency(records, by=by)
  fig = _figure()
  ax = fig.add_subplot()
  width = 0.8 / max(len(freq), 1)
  for k, (name, f) in enumerate(freq.items()):
    ax.bar(np.asarray(f["generation"]) + (k - (len(freq) - 1) / 2) * width, f["count"], width, label=name)
  ax.set_xlabel("bronchial generation")
  ax.set_ylabel("trajectories reaching it")
  ax.legend()
  return _save(fig, path)


def plot_max_generation_per_trajectory(records, path: str, by: str = "method") -> str:
  """Phantom Fig. H: the maximum generation each method reached on each target, with the planned depth."""
  rows = _rows(records)
  targets = _methods(rows, "target")
  methods = _methods(rows, by)
  fig = _figure(max(6.4, 0.45 * len(targets) + 2), 4.0)
  ax = fig.add_subplot()
  width = 0.8 / max(len(methods), 1)
  x = np.arange(len(targets))
  for k, m in enumerate(methods):
    gens = [np.mean([r["max_generation"] for r in rows if r["target"] == t and str(r[by]) == m] or [np.nan])
            for t in targets]
    ax.bar(x + (k - (len(methods) - 1) / 2) * width, gens, width, label=m)
  planned = [next((r["target_generation"] for r in rows if r["target"] == t and r.get("target_generation")
                   is not None), np.nan) for t in targets]
  if np.isfinite(np.asarray(planned, np.float64)).any():
    ax.scatter(x, planned, marker="_", s=300, color="k", zorder=3, label="planned target")
  ax.set_xticks(x, targets, rotation=60)
  ax.set_ylabel("max generation reached")
  ax.legend(fontsize="small")
  return _save(fig, path)


def plot_time_and_actions(records, path: str, by: str = "method") -> str:
  """Phantom Fig. F/G, ex vivo E, in vivo G: procedure time and action count per method."""
  rows = _rows(records)
  groups = _methods(rows, by)
  fig = _figure(8.0, 3.6)
  for i, (metric, label) in enumerate((("procedure_time_s", "procedure time (s)"),
                                       ("action_count", "actions (switch included)"))):
    _strip_box(fig.add_subplot(1, 2, i + 1), groups, [_values(rows, by, g, metric) for g in groups], label)
  return _save(fig, path)


def plot_ssim(records, path: str, by: str | Sequence[str] = "method") -> str:
  """Phantom Fig. J/K, in vivo D: best-pair SSIM against the expert's final views, per group (pass
  by=("method", "condition") for clean vs artifact)."""
  rows = _rows(records)
  for r in rows:
    r["_group"] = metrics_lib.group_key(r, by)
  groups = _methods(rows, "_group")
  fig = _figure(max(4.0, 1.2 * len(groups) + 2), 3.6)
  _strip_box(fig.add_subplot(), groups, [_values(rows, "_group", g, "ssim") for g in groups],
             f"SSIM, best pair in final {metrics_lib.SSIM_WINDOW} frames")
  return _save(fig, path)


def plot_success_by_generation(records, path: str, by: str = "method") -> str:
  """Ex vivo Fig. D: success rate at each generation among trajectories planned that deep."""
  table = metrics_lib.success_by_generation(records, by=by)
  fig = _figure()
  ax = fig.add_subplot()
  for name, t in table.items():
    ax.plot(t["generation"], 100.0 * np.asarray(t["rate"]), marker="o", label=f"{name} (n={t['n'][0]})")
  ax.axhline(80.0, color="0.6", ls="--", lw=0.8)
  ax.set_ylim(0, 105)
  ax.set_xlabel("bronchial generation")
  ax.set_ylabel("success (%) of trajectories planned that deep")
  ax.legend()
  return _save(fig, path)


def plot_behaviour(records, path: str, by: str = "method") -> str:
  """In vivo Fig. H: lateral-adjustment vs forward-progression rate per trial, mean +- SD per method."""
  rows = _rows(records)
  fig = _figure(5.0, 4.4)
  ax = fig.add_subplot()
  for m in _methods(rows, by):
    pts = np.asarray([(r["lateral_adjustment_per_min"], r["forward_progression_per_min"]) for r in rows
                      if str(r[by]) == m and r["lateral_adjustment_per_min"] is not None], np.float64)
    if not pts.size:
      continue
    (line,) = ax.plot(pts[:, 0], pts[:, 1], "o", alpha=0.45, label=m)
    sd = pts.std(0, ddof=1) if len(pts) > 1 else np.zeros(2)
    ax.errorbar(*pts.mean(0), xerr=sd[0], yerr=sd[1], fmt="s", ms=8, color=line.get_color(), capsize=3)
  ax.set_xlabel("lateral adjustment rate (bends / min)")
  ax.set_ylabel("forward progression rate (forward / min)")
  ax.legend()
  return _save(fig, path)


def plot_all(records, outdir: str, by: str = "method") -> dict[str, str]:
  """Every panel into outdir; per-trial metrics are computed once (SSIM is the costly one)."""
  rows = _rows(records)
  return {
      "generation_frequency": plot_generation_frequency(rows, os.path.join(outdir, "generation_frequency.png"), by),
      "max_generation": plot_max_generation_per_trajectory(rows, os.path.join(outdir, "max_generation.png"), by),
      "time_and_actions": plot_time_and_actions(rows, os.path.join(outdir, "time_and_actions.png"), by),
      "ssim": plot_ssim(rows, os.path.join(outdir, "ssim.png"), by),
      "success_by_generation": plot_success_by_generation(rows, os.path.join(outdir, "success_by_generation.png"),
                                                          by),
      "behaviour": plot_behaviour(rows, os.path.join(outdir, "behaviour.png"), by),
  }
