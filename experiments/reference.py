"""The reference agent's whole recipe, from an empty data directory to the bundle, as one command:

  broncho reference --config experiments/reference.py:cpu,data_dir=data --workdir runs/ref --out bundles/new_ref

Stages (broncho_jax/workflows/reference.py runs them in order, each resumed if it was done):
1. the datasets of `builds` (the expert corpora, the branch-contrast pairs and the two offline benchmarks);
2. round 0: behaviour cloning of `agent` (experiments/reactive.py's `cpu` variant) on the corpora;
3. the DAgger rounds of `rounds`: the last round's agent flies training phantoms, the expert labels what it
   saw, the recordings join the mixture, and the agent is fine-tuned from its last weights. Rounds 1-2 fly
   trees 1-6 (those of the corpora); rounds 3-4 fly trees nobody trained on;
4. the export of the last round to `--out`.

These are the stages and numbers of the README's hand-run recipe (round 4 of it is the committed bundle), with
the branch-choice benchmark built once at 500 pairs, and one change, measured (README, "the one command"): the
branch-contrast pairs (one frame with each child's subgoal, labels that differ) are in the mixture from round
0, not added at round 3, so the agents that fly the DAgger rounds already read their goal at bifurcations.
Variant `tiny_cpu` is the same pipeline at test scale.
"""
from __future__ import annotations

import os

import ml_collections

from broncho_jax import configs
from broncho_jax.configs.datasets import dataset_path

_REACTIVE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "reactive.py")


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  a = configs.parse_config_arg(arg, {"data_dir": "data"}, variant="cpu")
  variant, data_dir = a["variant"], a["data_dir"]
  if variant not in ("cpu", "tiny_cpu"):
    raise ValueError(f"unknown variant {variant!r}; use cpu (the reference agent) or tiny_cpu (tests)")
  tiny = variant == "tiny_cpu"
  # (dataset, scale): the expert corpora at their own scales, the pairs, and the offline benchmarks.
  dense, relabel, pairs, bench, branches = (0.01, 0.01, 0.01, 0.01, 0.01) if tiny else (6, 1, 4, 0.1, 0.5)
  c = ml_collections.ConfigDict()
  c.data_dir = data_dir
  c.builds = [{"dataset": "demos_phantoms_dense", "scale": dense},
              {"dataset": "demos_phantoms_relabel", "scale": relabel},
              {"dataset": "demos_phantoms_branches", "scale": pairs},
              {"dataset": "benchmark_phantom_heldout", "scale": bench},
              {"dataset": "benchmark_branches_heldout", "scale": branches}]
  reactive = configs.load_module(_REACTIVE)
  c.agent = reactive.get_config(f"{variant},data_dir={data_dir},corpus=phantoms_dense@{dense}+phantoms_relabel@"
                                f"{relabel},bench_scale={bench},branches=1,branches_scale={branches}")
  c.agent.train.steps = 4 if tiny else 10000
  c.agent.input.mixture = list(c.agent.input.mixture) + [
      {"name": "phantoms_branches", "path": dataset_path("demos_phantoms_branches", pairs, data_dir), "weight": 5.0}]
  # Each round: trees flown, beta (chance per step of executing the expert's action), fine-tuning steps,
  # steps per flight, the weight of its recordings, entries joining the mixture, new weights of older ones.
  # Rounds 3-4 fly new anatomy (trees 13-32: no corpus holds them) and weigh their recordings above the
  # older rounds', whose states the agent no longer visits as often.
  steps = (2, 2, 2, 2) if tiny else (3000, 3000, 5000, 4000)
  flight = (30, 30, 30, 30) if tiny else (300, 300, 400, 400)
  c.rounds = [
      {"trees": [1, 2, 3, 4, 5, 6], "beta": 0.3, "steps": steps[0], "max_steps": flight[0], "weight": 6.0},
      {"trees": [1, 2, 3, 4, 5, 6], "beta": 0.15, "steps": steps[1], "max_steps": flight[1], "weight": 6.0},
      {"trees": list(range(13, 25)), "beta": 0.3, "steps": steps[2], "max_steps": flight[2], "weight": 8.0,
       "reweight": {"dagger1": 4.0, "dagger2": 4.0}},
      {"trees": list(range(25, 33)), "beta": 0.2, "steps": steps[3], "max_steps": flight[3], "weight": 8.0},
  ]
  # Held-out phantom flights after every round (dagger.json's closed-loop figures): "" all 17 targets,
  # "none" for no flights (the final bundle is measured by `broncho eval` either way).
  c.eval_targets = ""
  c.eval_steps = 400
  c.seed = 0
  return c
