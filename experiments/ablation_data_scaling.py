"""Data-scaling ablation (paper Fig. S14): the reactive agent trained on growing corpora, judged offline.

  broncho data build --dataset demos_phantom --scale 0.5 --data-dir data          (and explore_phantom,
  demos_exvivo, benchmark_phantom_heldout, benchmark_invivo_heldout at the same scale)
  broncho train --config experiments/cyclegan.py:small,data_dir=data --workdir runs/cyclegan_small
  python -m data_pipeline.synthesis --cyclegan runs/cyclegan_small --explore <explore dir> --data-dir data
  python -m experiments.ablation_data_scaling --workdir runs/ablation --data-dir data --synthetic <printed path>

Arms: (a) `manual`: the manual phantom demonstrations; (b) `synthetic`: + the CycleGAN synthetic phantom
instances; (c) `exvivo`: + the ex vivo demonstrations. Components are weighted by the paper's instance
counts (2,865 / 8,275 / 5,414), i.e. the pooled corpus of the paper; every arm trains the same number of
steps from the same seed. Each arm is scored by precision, recall and F1 (samples average: per pair,
precision = prediction in the acceptable set, recall = that over the set's size) on the held-out phantom
benchmark and the in vivo-domain benchmark, next to the best constant-action predictor (forward is acceptable
in most benchmark pairs, so a collapsed agent scores well on samples-averaged P/R/F1; macro-F1 exposes it).
With `--untranslated PATH` (synthesis with the identity instead of the generator) a control arm trains on (b)
with raw post frames as goals. `run` writes results.json, results.md and results.png.

As a training config: `--config experiments/ablation_data_scaling.py:synthetic,data_dir=...,synthetic=PATH`
(arm first; the reactive `small` model and recipe otherwise). `sweep()` lists the three arms' overrides.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import ml_collections
import numpy as np

from data_pipeline import corpus
from data_pipeline.build import dataset_path

ARMS = ("manual", "synthetic", "exvivo")
# Control (run when its dataset is given): (b) with the post frames left untranslated (`synthesis.synthesize`
# with the identity), which separates what the extra triplets bring from what the translation brings.
CONTROL = "untranslated"
ARM_LABELS = {"manual": "(a) manual phantom", "synthetic": "(b) + CycleGAN synthetic",
              "exvivo": "(c) + ex vivo", CONTROL: "control: (b) with untranslated goals"}
BENCHMARKS = {"phantom_heldout": "benchmark_phantom_heldout", "invivo_heldout": "benchmark_invivo_heldout"}
METRICS = ("precision_samples", "recall_samples", "f1_samples", "f1_macro")


def parse_arg(arg: str | None) -> dict[str, str]:
  parts = (arg or "manual").split(",")
  out = {"arm": parts[0], "variant": "small", "data_dir": "data", "scale": "0.5", "synthetic": "", "untranslated": ""}
  for p in parts[1:]:
    k, _, v = p.partition("=")
    if k not in out:
      raise ValueError(f"unknown config argument {k!r}; known: {sorted(out)}")
    out[k] = v
  if out["arm"] not in ARMS + (CONTROL,):
    raise ValueError(f"unknown arm {out['arm']!r}; use one of {ARMS + (CONTROL,)}")
  return out


def mixture(arm: str, data_dir: str, scale: float, synthetic: str, untranslated: str = "") -> list[dict]:
  """The training mixture of one arm (weights: the paper's instance counts, i.e. the pooled corpus)."""
  paper = corpus.PAPER_INSTANCES
  out = [{"name": "phantom_manual", "path": dataset_path("demos_phantom", scale, data_dir),
          "weight": float(paper["phantom_manual"])}]
  if arm == CONTROL:
    if not untranslated:
      raise ValueError("the control arm needs the untranslated dataset path (config argument untranslated=PATH)")
    return out + [{"name": "phantom_synthetic", "path": untranslated, "weight": float(paper["phantom_synthetic"])}]
  if arm in ("synthetic", "exvivo"):
    if not synthetic:
      raise ValueError(f"arm {arm!r} needs the synthetic dataset path (config argument synthetic=PATH)")
    out.append({"name": "phantom_synthetic", "path": synthetic, "weight": float(paper["phantom_synthetic"])})
  if arm == "exvivo":
    out.append({"name": "exvivo", "path": dataset_path("demos_exvivo", scale, data_dir),
                "weight": float(paper["exvivo"])})
  return out


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  from broncho_jax import configs
  a = parse_arg(arg)
  scale = float(a["scale"])
  here = os.path.dirname(os.path.abspath(__file__))
  c = configs.load_config(f"{here}/reactive.py:{a['variant']},data_dir={a['data_dir']},scale={a['scale']}")
  c.input.mixture = mixture(a["arm"], a["data_dir"], scale, a["synthetic"], a["untranslated"])
  # Both benchmarks, whole; no validation-split eval (the arms' training sets differ, their val sets too).
  c.evals = ml_collections.ConfigDict({
      name: {"mixture": [{"name": "benchmark", "path": dataset_path(ds, scale, a["data_dir"]), "weight": 1.0}],
             "split": "all", "batch_size": 64} for name, ds in BENCHMARKS.items()})
  c.train.steps = 400
  c.train.eval_every = 400
  c.train.ckpt_every = 400
  c.train.log_every = 50
  return c


def sweep(arg: str | None = None) -> list[dict]:
  """The three arms as `input.mixture` overrides of the `manual` config (lists as JSON, as the CLI takes them)."""
  a = parse_arg(arg)
  return [{"input.mixture": json.dumps(mixture(arm, a["data_dir"], float(a["scale"]), a["synthetic"] or
                                               "SYNTHETIC_PATH"))} for arm in ARMS]


# ------------------------------------------------------------------------------------------ run + report
def run(workdir: str, data_dir: str, synthetic: str, *, untranslated: str = "", scale: float = 0.5,
        steps: int = 400, batch_size: int = 32, seed: int = 0, progress: bool = True) -> dict:
  """Trains and evaluates the three arms (and the control if `untranslated` is given; one work directory
  each; finished arms resume as done), then writes results.json / results.md / results.png in `workdir`."""
  from broncho_jax.train import loop, tasks
  os.makedirs(workdir, exist_ok=True)
  results = {"scale": scale, "steps": steps, "batch_size": batch_size, "seed": seed, "arms": {},
             "baselines": {b: constant_baseline(dataset_path(ds, scale, data_dir)) for b, ds in BENCHMARKS.items()}}
  for arm in ARMS + ((CONTROL,) if untranslated else ()):
    cfg = get_config(f"{arm},data_dir={data_dir},scale={scale},synthetic={synthetic},untranslated={untranslated}")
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
  from broncho_jax.eval import offline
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


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(description="data-scaling ablation (paper Fig. S14) at CPU scale")
  p.add_argument("--workdir", required=True)
  p.add_argument("--data-dir", required=True, help="where the demos/benchmark datasets were built")
  p.add_argument("--synthetic", required=True, help="path of the synthetic dataset (data_pipeline.synthesis)")
  p.add_argument("--untranslated", default="", help="optional control: synthesis with the identity (raw goals)")
  p.add_argument("--scale", type=float, default=0.5)
  p.add_argument("--steps", type=int, default=400)
  p.add_argument("--batch-size", type=int, default=32)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--no-progress", action="store_true")
  args = p.parse_args(argv)
  res = run(args.workdir, args.data_dir, args.synthetic, untranslated=args.untranslated, scale=args.scale,
            steps=args.steps, batch_size=args.batch_size, seed=args.seed, progress=not args.no_progress)
  print(json.dumps({arm: {b: {k: r[b].get(k) for k in METRICS} for b in BENCHMARKS}
                    for arm, r in res["arms"].items()}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
