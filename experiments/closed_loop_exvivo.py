"""Paper Fig. 4 D, E: ex vivo-like porcine lungs, every reachable segment of three held-out trees.

  broncho eval --config experiments/closed_loop_exvivo.py:small,reactive=runs/reactive_small --workdir runs/exp_exvivo

The paper flew 59 trajectories in three porcine lungs; here the three ex vivo evaluation trees (seeds 100-102,
never trained on) with the ex vivo look (tissue colour, mucus, blood, bubbles), all Boyden segments the planner
reaches. Success is reported by generation.
"""
from broncho_jax.configs import closed_loop as experiment


def get_config(arg=None):
  a = experiment.parse_arg(arg)
  seeds = [100] if a["variant"] == "tiny" else [100, 101, 102]
  return experiment.closed_loop_config("exvivo", a, {"species": "porcine", "tree_seeds": seeds, "domain": "exvivo"},
                                       experiment.baseline_methods(a))
