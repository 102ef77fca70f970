"""Paper Fig. 3 G, K: lens contamination on five trajectories (LB5, LB10, RB2, RB5, RB10).

  broncho eval --config experiments/closed_loop_lens.py:small,reactive=runs/reactive_small --workdir runs/exp_lens

Every frame the agents see passes through a per-trial lens film (`sim.lens`, strength calibrated so the clean vs
contaminated SSIM matches the paper's 0.589); the expert flies the clean scene as the reference.
"""
from broncho_jax.configs import closed_loop as experiment

TARGETS = ["LB5", "LB10", "RB2", "RB5", "RB10"]


def get_config(arg=None):
  a = experiment.parse_arg(arg)
  return experiment.closed_loop_config("lens_contamination", a, {"targets": TARGETS, "lens_contamination": True},
                                       experiment.baseline_methods(a))
