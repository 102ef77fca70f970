"""The data-scaling ablation (paper Fig. S14) as one job: `broncho data-scaling --workdir W --data-dir D
--synthetic SYN`. Trains the reactive agent on each arm of experiments/ablation_data_scaling.py (one work
directory each; finished arms resume as done), scores every arm on both offline benchmarks beside the best
constant-action predictor, and writes results.json, results.md and results.png in the work directory.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from broncho_jax import configs
from broncho_jax.configs.datasets import dataset_path

_EXPERIMENT = "ablation_data_scaling.py"
_ablation = configs.load_module(configs.experiment_spec(_EXPERIMENT))   # the arms, labels and metrics it defines
ARMS, CONTROL, ARM_LABELS = _ablation.ARMS, _ablation.CONTROL, _ablation.ARM_LABELS
BENCHMARKS, METRICS = _ablation.BENCHMARKS, _ablation.METRICS


def _arm_config(arg: str):
  return configs.load_config(configs.experiment_spec(_EXPERIMENT, arg))


def run(workdir: str, data_dir: str, synthetic: str, *, untranslated: str = "", scale: float = 0.5,
        steps: int = 400, batch_size: int = 32, seed: int = 0, progress: bool = True) -> dict:
  """Trains and evaluates the three arms (and the control if `untranslated` is given; one work directory
  each; finished arms resume as done), then writes results.json / results.md / results.png in `workdir`."""
  from broncho_jax.train import loop, tasks
  os.makedirs(workdir, exist_ok=True)
  results = {"scale": scale, "steps": steps, "batch_size": batch_size, "seed": seed, "arms": {},
             "baselines": {b: constant_baseline(dataset_path(ds, scale, data_dir)) for b, ds in BENCHMARKS.items()}}
  for arm in ARMS + ((CONTROL,) if untranslated else ()):
    cfg = _arm_config(f"{arm},data_dir={data_dir},scale={scale},synthetic={synthetic},untranslated={untranslated}")
    cfg.train.steps, cfg.train.eval_every, cfg.train.ckpt_every = steps, steps, steps
    cfg.input.batch_size, cfg.seed = batch_size, seed
    t0 = time.time()
    out = loop.train(cfg, os.path.join(workdir, arm), tasks.get_task("reactive"), progress=progress)
    m = out["metrics"]
    missing = [f"eval/{b}/{k}" for b in BENCHMARKS for k in METRICS if f"eval/{b}/{k}" not in m]
    if missing:
      # A resumed, finished run has no fresh evals in its return value: read them back from its log.
      m = _last_evals(os.path.join(workdir, arm))
    results["arms"][arm] = {
        "label": ARM_LABELS[arm], "mixture": [{k: e[k] for k in ("name", "path", "weight")} for e in cfg.input.mixture],
        "instances": {e["name"]: _instances(e["path"]) for e in cfg.input.mixture},
        "seconds": round(time.time() - t0, 1),
        **{b: {k.split("/")[-1]: float(v) for k, v in m.items() if k.startswith(f"eval/{b}/")} for b in BENCHMARKS}}
  write_report(results, workdir)
  return results


def constant_baseline(benchmark_path: str) -> dict:
  """Metrics of the best constant predictor (one action for every pair, chosen by F1) on a benchmark: the
  floor a trained agent must beat (forward is acceptable in most pairs of a centreline-following benchmark)."""
  from broncho_jax.metrics import offline
  from data_pipeline.sources import StepSource
  src = StepSource(benchmark_path, history=0)
  acceptable = np.stack([src[i]["acceptable"] for i in range(len(src))])
  scores = [offline.multilabel_prf(np.full(len(acceptable), a), acceptable) for a in range(acceptable.shape[1])]
  best = int(np.argmax([s["f1_samples"] for s in scores]))
  return {"action": best, **{k: float(scores[best][k]) for k in METRICS}}


def _instances(path: str) -> int:
  with open(os.path.join(path, "metadata.json")) as f:
    return int(sum(r["length"] for r in json.load(f)["episodes"]))


def _last_evals(run_dir: str) -> dict:
  from broncho_jax.train import metrics
  out = {}
  for row in metrics.read_metrics(run_dir):
    out.update({k: v for k, v in row.items() if k.startswith("eval/")})
  return out


_SHORT = {"precision_samples": "P", "recall_samples": "R", "f1_samples": "F1", "f1_macro": "macro-F1"}


def write_report(results: dict, workdir: str) -> dict[str, str]:
  paths = {k: os.path.join(workdir, f"results.{k}") for k in ("json", "md", "png")}
  with open(paths["json"], "w") as f:
    json.dump(results, f, indent=2)
  lines = [f"# Data-scaling ablation (scale {results['scale']}, {results['steps']} steps x batch "
           f"{results['batch_size']}, seed {results['seed']})", "",
           "| arm | train instances | " + " | ".join(f"{b.split('_')[0]} {_SHORT[k]}" for b in BENCHMARKS
                                                      for k in METRICS) + " |",
           "|---|---|" + "---|" * (len(BENCHMARKS) * len(METRICS))]
  for arm, r in results["arms"].items():
    cells = [f"{r[b].get(k, float('nan')):.3f}" for b in BENCHMARKS for k in METRICS]
    lines.append(f"| {r['label']} | {sum(r['instances'].values())} | " + " | ".join(cells) + " |")
  base = results.get("baselines", {})
  if base:
    cells = [f"{base[b][k]:.3f}" for b in BENCHMARKS for k in METRICS]
    actions = sorted({base[b]["action"] for b in BENCHMARKS})
    lines.append(f"| best constant action ({', '.join(map(str, actions))}) | - | " + " | ".join(cells) + " |")
  first = next(iter(results["arms"].values()))
  lines += ["", "P/R/F1: samples average (a prediction is correct if it is in the pair's acceptable set); macro-F1: "
            "per action class, averaged. Chance accuracy: " + ", ".join(
                f"{b} {first[b].get('chance_accuracy', float('nan')):.3f}" for b in BENCHMARKS) + ".",
            "The constant row predicts one action (0 = forward) for every pair: an agent at or near it in P/R/F1 "
            "with macro-F1 ~0.13 has collapsed onto that action."]
  with open(paths["md"], "w") as f:
    f.write("\n".join(lines) + "\n")
  _plot(results, paths["png"])
  return paths


def _plot(results: dict, path: str) -> None:
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure
  fig = Figure(figsize=(11, 3.8), dpi=110)
  FigureCanvasAgg(fig)
  arms = list(results["arms"])
  x = np.arange(len(METRICS))
  for i, b in enumerate(BENCHMARKS):
    ax = fig.add_subplot(1, len(BENCHMARKS), i + 1)
    width = 0.8 / len(arms)
    for j, arm in enumerate(arms):
      vals = [results["arms"][arm][b].get(k, np.nan) for k in METRICS]
      ax.bar(x + (j - (len(arms) - 1) / 2) * width, vals, width, label=results["arms"][arm]["label"])
    if results.get("baselines"):
      base = results["baselines"][b]
      ax.hlines([base[k] for k in METRICS], x - 0.45, x + 0.45, colors="k", linestyles="--", linewidth=1,
                label=f"constant action {base['action']}")
    ax.set_xticks(x, [_SHORT[k] for k in METRICS])
    ax.set_ylim(0, 1)
    ax.set_title(b.replace("_", " "))
    ax.grid(axis="y", alpha=0.3)
  fig.axes[0].legend(fontsize=6, loc="upper right")
  fig.tight_layout()
  fig.savefig(path)


def run_from_args(args) -> dict:
  res = run(args.workdir, args.data_dir, args.synthetic, untranslated=args.untranslated, scale=args.scale,
            steps=args.steps, batch_size=args.batch_size, seed=args.seed, progress=not args.no_progress)
  return {arm: {b: {k: r[b].get(k) for k in METRICS} for b in BENCHMARKS} for arm, r in res["arms"].items()}
