"""How good the world-model critic is: rollouts, decisions and sampler fidelity (broncho_jax/eval/critic_quality.py).

  broncho eval --config experiments/critic_quality.py:small,vae=runs/vae,dit=runs/wm[,reactive=R] --workdir W

writes W/critic_quality.json and W/critic_quality_grid.png. Variants (the argument before any comma): `small`
(the `small` critic: 1 context frame, 5-step rollouts; tens of minutes on this CPU, most of it the DDPM chain),
`tiny` (tests: seconds of simulation, a few decisions). Further `key=value` pairs: vae / dit (trained runs; both
empty: a fresh init of the variant, which only exercises the pipeline), reactive (a reactive run or bundle for
the top-1 column; `bundle` is a synonym), seed. Everything else: `--config.section.key=value`.
"""
from __future__ import annotations

import ml_collections

from broncho_jax import configs
from broncho_jax.constants import HELDOUT_PHANTOM_SEED


def parse_arg(arg: str | None) -> dict[str, str]:
  return configs.parse_config_arg(arg, {"vae": "", "dit": "", "reactive": "", "bundle": "", "seed": "0"})


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  a = parse_arg(arg)
  variant, seed = a["variant"], int(a["seed"])
  if variant not in ("small", "tiny"):
    raise ValueError(f"unknown variant {variant!r}; use small or tiny")
  c = ml_collections.ConfigDict()
  c.kind = "critic_quality"     # `broncho eval` dispatches on it (closed-loop experiments have none)
  c.name = f"critic_quality_{variant}"
  c.variant = variant
  c.critic = ml_collections.ConfigDict({"vae_workdir": a["vae"], "dit_workdir": a["dit"]})
  c.reactive = a["reactive"] or a["bundle"]
  # The held-out phantom, flown by the expert with random bursts (epsilon per step) to get recovery states.
  # Targets: one per lobe, so the flights cross the carina and lobar bifurcations both ways.
  c.world = ml_collections.ConfigDict({"tree_seed": HELDOUT_PHANTOM_SEED, "seed": seed, "epsilon": 0.15,
                                       "targets": ["RB1", "RB4", "RB9", "LB1+2", "LB4", "LB10"], "max_steps": 500})
  # Rollouts: n_states flown states x 6 motions held `horizon` steps (capped at the DiT's trained K).
  c.rollout = ml_collections.ConfigDict({"n_states": 24, "horizon": 5, "sampler": "ddim", "ddim_steps": 4,
                                         "batch_size": 12, "seed": seed})
  # Decisions: the critic as deployed (DDIM with ddim_steps); ceilings: the same rule on the candidates'
  # rendered true futures and on shift_last (eval/decision_ceiling.py; seconds of rendering and LPIPS).
  # plan: the candidates' K-step action sequences, "held" (the first action K times) or "then_forward".
  # ceiling_plans: the plans whose ceilings are measured (each costs a render of every candidate's future).
  c.decisions = ml_collections.ConfigDict({"n": 100, "seed": seed, "ddim_steps": 4, "ceilings": True,
                                           "plan": "held", "ceiling_plans": ["held", "then_forward"]})
  # DDPM (T = 1000 denoising steps per decision) is the cost here: ~1000x a DDIM-1 decision, so a subset;
  # n = 0 skips the section.
  # ddpm_reseed: a second DDPM chain under another key (DDPM is stochastic; measured at n = 8: see the README).
  c.agreement = ml_collections.ConfigDict({"n": 24, "ddim_steps": [1, 2, 4, 8, 16, 32], "threshold": 0.95,
                                           "ddpm_reseed": True})
  if variant == "tiny":
    c.world.targets, c.world.max_steps = ["RB1", "LB10"], 250
    c.rollout.n_states, c.rollout.batch_size = 2, 6
    c.decisions.n = 6
    c.decisions.ceiling_plans = ["held"]
    c.agreement.n, c.agreement.ddim_steps, c.agreement.ddpm_reseed = 2, [1, 2], False
  return c
