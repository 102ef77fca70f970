"""Paper Fig. 5: in vivo-like flights with respiration, 7 targets, 4 of them with a nodule.

  broncho eval --config experiments/closed_loop_invivo.py:small,reactive=runs/reactive_small --workdir runs/exp_invivo

A held-out porcine tree (seed 200) with the in vivo look and respiration (3.5 % airway scale at a 4 s period).
Reported: endpoint distance to the expert's endpoint, SSIM best pair of the final frames, time, actions, the
distance to the nodule for the nodule targets, lateral-adjustment and forward-progression rates.
"""
from broncho_jax.configs import closed_loop as experiment

TARGETS = ["RB1", "RB2", "RB4", "RB6", "LB3", "LB6", "LB10"]
NODULES = ["RB2", "RB6", "LB6", "LB10"]


def get_config(arg=None):
  a = experiment.parse_arg(arg)
  world = {"species": "porcine", "tree_seeds": [200], "domain": "invivo", "respiration_amplitude": 0.035,
           "targets": TARGETS, "nodules": NODULES}
  return experiment.closed_loop_config("invivo", a, world, experiment.baseline_methods(a))
