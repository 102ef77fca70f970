"""The closed-loop experiment configs' shared builders (experiments/closed_loop_*.py, hierarchy curves).

A config names a world (species, held-out tree seeds, targets, appearance domain, respiration, lens
contamination), the methods (expert oracle, GNM, ViNT = the reactive agent alone, ours = the full
hierarchy, or ablations of ours) and the trial seeds; broncho_jax/eval/experiment.py runs it.
Plain ConfigDicts: loading an experiment config imports no simulator and no training library.
"""
from __future__ import annotations

import ml_collections

from broncho_jax.configs import parse_config_arg
from broncho_jax.constants import HELDOUT_PHANTOM_SEED

# Run directories a config names unless told otherwise; one that is not there is skipped with a warning when the
# experiment runs (a method's run: that method; the VAE or DiT run: the critic, which summary.json then reports
# off), so `broncho eval` works before every model has been trained.
DEFAULT_RUNS = {"reactive": "runs/reactive_small", "gnm": "runs/gnm_small", "vae": "runs/vae_small",
                "dit": "runs/world_model_small"}


def parse_arg(arg: str | None) -> dict[str, str]:
  """`variant[,reactive=DIR][,gnm=DIR][,vae=DIR][,dit=DIR][,max_steps=N][,late=DIR]` of an experiment config
  (`late`: a late-fusion reactive run, for the fusion ablation)."""
  out = parse_config_arg(arg, {**DEFAULT_RUNS, "max_steps": "", "late": ""})
  if out["variant"] not in ("small", "paper", "tiny"):
    raise ValueError(f"unknown variant {out['variant']!r}; use small, paper or tiny")
  return out


def method(name: str, kind: str, workdir: str = "", **options) -> dict:
  return {"name": name, "kind": kind, "workdir": workdir, "options": options}


def baseline_methods(a: dict) -> list[dict]:
  """The paper's comparison: expert, GNM, ViNT (the reactive agent alone) and ours (the full hierarchy).

  Ours is `hierarchy="ours"` (agents/navigator.py: dense priors on the relocalised route map, switch oversight,
  odometry) on top of the paper's triggers and consensus. With the reference bundle on the held-out phantom
  (400 steps, no critic) it measured 17/17 against 14/17 for the paper's rules alone and 13/17 for the agent
  alone, and 17/17 vs 12/17 vs 10/17 on tree 2000; the paper's rules fly as `paper_rules` in the ablations.
  Before the odometry the navigator lost the trained agent in the trachea and ours read 0/17."""
  return [method("expert", "expert"), method("gnm", "gnm", a["gnm"]), method("vint", "reactive", a["reactive"]),
          method("ours", "ours", a["reactive"], hierarchy="ours")]


def closed_loop_config(name: str, a: dict, world: dict, methods: list[dict], *, seeds=(0,),
                       max_steps: int = 600, reference: str = "ours"):
  """`max_steps` (small and paper; tiny flies 120): at least 300 so every component can fire -- the expert
  needs 119-178 steps to the held-out phantom's targets and reaches the LLM's trigger subgoal after 90-143."""
  c = ml_collections.ConfigDict()
  c.name = name
  c.world = ml_collections.ConfigDict({"species": "human", "tree_seeds": [HELDOUT_PHANTOM_SEED],
                                       "targets": [], "domain": "phantom", "respiration_amplitude": 0.0,
                                       "lens_contamination": False, "nodules": [], "nodule_offset_mm": 5.0,
                                       **world})
  c.methods = [ml_collections.ConfigDict(m) for m in methods]
  c.seeds = list(seeds)
  c.max_steps = int(a["max_steps"] or (120 if a["variant"] == "tiny" else max_steps))
  c.dwell_s = 3.0
  c.start_offset_mm = 0.0
  c.reference = reference
  c.critic = ml_collections.ConfigDict({"vae_workdir": a["vae"], "dit_workdir": a["dit"], "options": {}})
  return c
