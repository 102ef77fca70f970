"""The hierarchy curve (issue #21): does the strategic side rescue a reactive agent that errs at a known rate?

  broncho eval --config experiments/hierarchy_curve.py:small --workdir runs/hierarchy_curve
  broncho eval --config experiments/hierarchy_curve.py:small --workdir W --config.world.tree_seeds=[1001]

Controllable reactive agents (eval/controllable.py) fly the held-out phantom (human tree seed 1000) with
random errors at rates 0.1-0.5 and left/right mirrored at bifurcations, each flown by the agent alone, the
paper's hierarchy and ours (eval/curve.py). `small` is sized to finish within 20 minutes on a 2-core CPU:
five targets across both lungs and all five lobes, 300 steps (the expert needs 119-178 to the phantom's
targets), random 0.1-0.5 and mirrored 1.0, four seeds of the errors' draws. `quick` is a third of it. `tiny`
is the test's: one target, one rate, a few steps.
"""
import ml_collections

from broncho_jax.constants import HELDOUT_PHANTOM_SEED

VARIANTS = {
    # One target per lobe (right upper, middle, lower; left upper, lower), fixed before any row was flown.
    # Six rows x three methods = 18 batched flights of five scopes: 1426 s measured on the 2-core CPU under a
    # load of about 7.5 (per flight 6-292 s; the last six, on a quieter machine, 6-8 s each), so well inside 20
    # minutes when idle (the quick variant: 247 s for 12 flights of three); 1508 s at 5f6a913 under a load of
    # 8-13 (ours' first flight, which builds the route maps, 369 s; its later ones 30-79 s) and 673 s at 8780a93
    # under a load of 4-6.4 (ours' first flight 113 s, the XLA cache warm). Mirrored runs first
    # and at 1.0 only (0.5 dropped to fit the budget): it is the row the strategic side has the hardest time with,
    # and a run cut short keeps the rows it finished.
    "small": {"targets": ["RB1", "RB4", "RB10", "LB3", "LB9"], "max_steps": 300,
              "errors": [("mirrored", [1.0]), ("random", [0.3, 0.1, 0.5, 0.2, 0.4])]},
    # A third of small's work (three targets, four rows) for a CPU shared with a training job.
    "quick": {"targets": ["RB1", "RB10", "LB9"], "max_steps": 300,
              "errors": [("random", [0.1, 0.3, 0.5]), ("mirrored", [1.0])]},
    "tiny": {"targets": ["RB1"], "max_steps": 40, "errors": [("random", [0.3])]},
}


def get_config(arg=None):
  variant = arg or "small"
  if variant not in VARIANTS:
    raise ValueError(f"unknown variant {variant!r}; use {sorted(VARIANTS)}")
  v = VARIANTS[variant]
  c = ml_collections.ConfigDict()
  c.name = f"hierarchy_curve_{variant}"
  c.runner = "hierarchy_curve"
  c.world = ml_collections.ConfigDict({"species": "human", "tree_seeds": [HELDOUT_PHANTOM_SEED],
                                       "targets": list(v["targets"]), "domain": "phantom",
                                       "respiration_amplitude": 0.0})
  c.errors = [ml_collections.ConfigDict({"kind": k, "rates": list(r)}) for k, r in v["errors"]]
  c.methods = ["reactive", "paper", "ours"]
  c.rank = 2              # the expert's label sits 2nd on an erroneous cycle: inside preop's top-3
  # Four seeds of the errors' random draws (small): n = 20 flights per row. With one (n = 5) the ordering of
  # two methods hung on a single flight (random 0.2: paper 2/5 vs reactive 3/5), and with two (n = 10) on two.
  # Seeds 0-3 took 279 s on an idle machine with a cold XLA cache (seeds 0-1: 1,266 s under a load of ~6 beside
  # two other jobs, 294 s on tree 2000 nearly idle), well inside the 20 minutes.
  c.seeds = [0, 1, 2, 3] if variant == "small" else [0]
  c.max_steps = int(v["max_steps"])
  # XLA's persistent compilation cache (eval/curve.py): a rerun skips the compiles. "" turns it off (tiny, the
  # test's, leaves no files behind).
  c.compilation_cache = "" if variant == "tiny" else "~/.cache/broncho-jax/xla"
  # Per-method HierarchicalController options (e.g. {"ours": {"oversight": False}} for an ablation).
  c.options = ml_collections.ConfigDict({"paper": {}, "ours": {}})
  # No world model is trained by default: the critic is off unless a DiT run is named here.
  c.critic = ml_collections.ConfigDict({"vae_workdir": "", "dit_workdir": "", "options": {}})
  return c
