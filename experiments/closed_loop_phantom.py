"""Paper Fig. 3 E, F, H, I, J: the 17 segmental targets of the phantom, ours vs GNM, ViNT and the expert.

  broncho eval --config experiments/closed_loop_phantom.py:small,reactive=runs/reactive_small,gnm=runs/gnm_small \
      --workdir runs/exp_phantom

Trials fly the held-out phantom (seed 1000), which no training set contains. Methods: the expert oracle, GNM,
ViNT (our reactive agent alone) and ours (reactive + preop + simulated LLM + consensus + world-model critic).
"""
from broncho_jax.configs import closed_loop as experiment


def get_config(arg=None):
  a = experiment.parse_arg(arg)
  return experiment.closed_loop_config("phantom", a, {}, experiment.baseline_methods(a))
