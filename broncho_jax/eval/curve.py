"""The hierarchy curve: success and maximum generation against a reactive agent's error rate and kind.

`broncho eval --config experiments/hierarchy_curve.py:small --workdir W` lands here (experiment.py dispatches
on `config.runner`). For every error kind and rate of the config, a controllable reactive agent
(eval/controllable.py: the expert made wrong on purpose, the expert's label at rank `rank`) flies every target
of each tree three ways, with the same error draws (the agent's generator is seeded by the trial seed, not by
the method):
  reactive  the agent alone (argmax of its logits);
  paper     the paper's hierarchy: sparse preop priors on triggers, LLM guidance (simulated provider), consensus;
  ours      the paper's plus agents/navigator.py (dense relocalised priors, switch oversight), critic on all.
The critic is used only if the config names trained world-model runs (experiment.load_critic).

Writes `W/curve.json` = {"rows": [{error_kind, error_rate, method, success, max_generation, n}, ...]}, with
success the share of trials that reached their planned endpoint and max_generation the mean maximum route
generation; `W/curve.png`; and `W/summary.json` (seconds, rows, and per row and method the components' decision
counts summed over trials, hierarchy.summarize_components).
"""
from __future__ import annotations

import logging
import os
import time

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from broncho_jax.eval import closed_loop, controllable, hierarchy, stats
from broncho_jax.sim import airway_gen, env as env_lib

METHODS = ("reactive", "paper", "ours")


def make_controller(method: str, agent, config, critic=None) -> hierarchy.HierarchicalController:
  """The controller of one curve method around a controllable agent."""
  if method == "reactive":   # no strategic agent: the StrategicAgent then always executes the reactive top-1
    return hierarchy.HierarchicalController(agent, preop=False, llm=False, critic=None)
  if method not in ("paper", "ours"):
    raise ValueError(f"unknown curve method {method!r}; use {METHODS}")
  opts = dict(config.get("options", {}).get(method, {}))
  return hierarchy.HierarchicalController(agent, hierarchy=method, critic=critic, seed=0, **opts)


def _add(total: dict, comps: dict) -> None:
  for name, c in comps.items():
    t = total.setdefault(name, {"proposed": 0, "accepted": 0, "rejected": 0, "_ok": 0.0, "_n": 0})
    for k in ("proposed", "accepted", "rejected"):
      t[k] += c[k]
    if c["acceptable_when_accepted"] is not None:
      t["_ok"] += c["acceptable_when_accepted"] * c["accepted"]
      t["_n"] += c["accepted"]


def _finish(total: dict) -> dict:
  out = {}
  for name, t in total.items():
    ok, n = t.pop("_ok"), t.pop("_n")
    out[name] = {**t, "acceptable_when_accepted": round(ok / n, 4) if n else None}
  return out


def _write_rows(workdir: str, cells: dict) -> list[dict]:
  rows = [{"error_kind": k, "error_rate": rate, "method": m, "success": float(np.mean(c["success"])),
           "max_generation": float(np.mean(c["gen"])), "n": len(c["success"])}
          for (k, rate, m), c in cells.items()]
  stats.write_json(os.path.join(workdir, "curve.json"), {"rows": rows})
  return rows


def _compilation_cache(path: str) -> None:
  """XLA's persistent compilation cache at `path` ("" = off). Why: on the shared 2-core CPU the curve's compiles
  (the renderer at three batch shapes, the planning flight's scan, the vmapped oracle) cost minutes before the
  first cycle is flown; a rerun with the same shapes loads them instead."""
  if path:
    import jax
    jax.config.update("jax_compilation_cache_dir", os.path.expanduser(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def run_curve(config, workdir: str, critic=None) -> dict:
  from broncho_jax.eval import experiment   # local: experiment dispatches to this module
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, "config.json"), "w") as f:
    f.write(config.to_json_best_effort(indent=2))
  world, t0 = config.world, time.time()
  _compilation_cache(config.get("compilation_cache", ""))
  methods = list(config.get("methods", METHODS))
  cells: dict[tuple, dict] = {}
  for tree_seed in world.tree_seeds:
    tree = airway_gen.tree_for(world.species, int(tree_seed))
    targets = experiment._targets(world, tree)
    env = env_lib.BatchedEnv(tree, experiment._env_config(world))   # plans once, flies every row
    # Item access: errors given on the command line (--config.errors='[{"kind": ..., "rates": [...]}]') are plain
    # dicts, the config's own are ConfigDicts; both index by key.
    for err in config.errors:
      kind = err["kind"]
      for rate in err["rates"]:
        for seed in config.seeds:
          for method in methods:
            agent = controllable.ControllableReactive(kind, float(rate), rank=int(config.rank), seed=int(seed))
            ctl = make_controller(method, agent, config, critic)
            t1 = time.time()
            results = closed_loop.run_trials(tree, targets, ctl, max_steps=int(config.max_steps), seed=int(seed),
                                             cfg=experiment._env_config(world), env=env)
            cell = cells.setdefault((kind, float(rate), method), {"success": [], "gen": [], "comps": {}})
            for r in results:
              cell["success"].append(float(r.success))
              cell["gen"].append(float(r.max_generation))
              _add(cell["comps"], r.extras.get("components", {}))
            _write_rows(workdir, cells)   # after every flight: a run cut short keeps the rows it finished
            logging.warning("curve %s %.2f %s on %s seed %s: %d/%d in %.0f s", kind, rate, method, tree.tree_id,
                         seed, sum(r.success for r in results), len(results), time.time() - t1)
  rows = _write_rows(workdir, cells)
  figure = plot_curve(rows, os.path.join(workdir, "curve.png"))
  summary = {"experiment": config.name, "workdir": workdir, "seconds": round(time.time() - t0, 1), "rows": rows,
             "figures": {"curve": figure},
             "components": {f"{k}/{rate:g}/{m}": _finish(c["comps"]) for (k, rate, m), c in cells.items()}}
  stats.write_json(os.path.join(workdir, "summary.json"), summary)
  return summary


def plot_curve(rows: list[dict], path: str) -> str:
  """Success (top) and mean maximum generation (bottom) against the error rate, one column per error kind."""
  kinds = list(dict.fromkeys(r["error_kind"] for r in rows))
  methods = list(dict.fromkeys(r["method"] for r in rows))
  fig = Figure(figsize=(3.2 * len(kinds) + 0.8, 5.6), dpi=110)
  FigureCanvasAgg(fig)
  axes = fig.subplots(2, len(kinds), squeeze=False)
  for col, kind in enumerate(kinds):
    for m in methods:
      pts = sorted((r["error_rate"], r["success"], r["max_generation"]) for r in rows
                   if r["error_kind"] == kind and r["method"] == m)
      x = [p[0] for p in pts]
      axes[0, col].plot(x, [p[1] for p in pts], marker="o", label=m)
      axes[1, col].plot(x, [p[2] for p in pts], marker="o", label=m)
    axes[0, col].set_title(kind)
    axes[0, col].set_ylim(-0.05, 1.05)
    axes[1, col].set_xlabel("error rate")
  axes[0, 0].set_ylabel("success")
  axes[1, 0].set_ylabel("mean max generation")
  axes[0, 0].legend(fontsize=8)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.tight_layout()
  fig.savefig(path)
  return path
