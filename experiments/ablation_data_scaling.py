"""Data-scaling ablation (paper Fig. S14): the reactive agent trained on growing corpora, judged offline.

  broncho data build --dataset demos_phantom --scale 0.5 --data-dir data          (and explore_phantom,
  demos_exvivo, benchmark_phantom_heldout, benchmark_invivo_heldout at the same scale)
  broncho train --config experiments/cyclegan.py:small,data_dir=data --workdir runs/cyclegan_small
  broncho synthesize --cyclegan runs/cyclegan_small --explore <explore dir> --data-dir data
  broncho data-scaling --workdir runs/ablation --data-dir data --synthetic <printed path>

Arms: (a) `manual`: the manual phantom demonstrations; (b) `synthetic`: + the CycleGAN synthetic phantom
instances; (c) `exvivo`: + the ex vivo demonstrations. Components are weighted by the paper's instance
counts (2,865 / 8,275 / 5,414), i.e. the pooled corpus of the paper; every arm trains the same number of
steps from the same seed. Each arm is scored by precision, recall and F1 (samples average: per pair,
precision = prediction in the acceptable set, recall = that over the set's size) on the held-out phantom
benchmark and the in vivo-domain benchmark, next to the best constant-action predictor (forward is acceptable
in most benchmark pairs, so a collapsed agent scores well on samples-averaged P/R/F1; macro-F1 exposes it).
With `--untranslated PATH` (synthesis with the identity instead of the generator) a control arm trains on (b)
with raw post frames as goals. `broncho data-scaling` (broncho_jax/workflows/data_scaling.py) trains the arms
and writes results.json, results.md and results.png.

As a training config: `--config experiments/ablation_data_scaling.py:synthetic,data_dir=...,synthetic=PATH`
(arm first; the reactive `small` model and recipe otherwise). `sweep()` lists the three arms' overrides.
"""
from __future__ import annotations

import json
import os

import ml_collections

from broncho_jax import configs
from broncho_jax.configs.datasets import PAPER_INSTANCES, dataset_path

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
  paper = PAPER_INSTANCES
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
