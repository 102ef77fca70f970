"""Untrained networks that respond to their input, for tests that compare two ways of computing the same outputs.

An untrained network with made-up (or init) BatchNorm statistics loses its signal block by block: the tiny
reactive agent's logits moved by ~1e-6-1e-5 (of 0.24) when every input changed, under the tolerances of the
equality tests run on it, so a step that ignored a cached frame or swapped two inputs passed them.
`calibrate_bn` sets the running statistics from real activations, which keeps every layer normalised, and
`assert_input_dependent` makes a test say so.
"""
import jax
import numpy as np
from flax import nnx

from broncho_jax.models.layers import BatchNorm


def randomize_bn(model, seed=0):
  """Non-trivial running statistics and affine BN parameters (init values would hide folding mistakes)."""
  rng = np.random.default_rng(seed)
  for _, m in nnx.iter_modules(model):
    if isinstance(m, BatchNorm):
      c = m.mean.shape[0]
      # device_put, not jnp.asarray: the latter compiles a conversion per new shape.
      for var, value in ((m.mean, 0.1 * rng.standard_normal(c)), (m.var, 0.5 + rng.random(c)),
                         (m.scale, 0.5 + rng.random(c)), (m.bias, 0.1 * rng.standard_normal(c))):
        var.set_value(jax.device_put(value.astype(np.float32)))
  return model


def calibrate_bn(model, *inputs, seed=0):
  """`randomize_bn`, then the running statistics of `inputs` (one training-mode pass with momentum 0, so they
  are exactly this batch's); returns the model in eval mode."""
  randomize_bn(model, seed)
  norms = [m for _, m in nnx.iter_modules(model) if isinstance(m, BatchNorm)]
  momenta = [m.momentum for m in norms]
  for m in norms:
    m.momentum = 0.0
  model.train()
  nnx.jit(lambda m, *x: m(*x))(model, *inputs)   # jitted: eagerly, one tiny agent's pass took 65 s here
  for m, momentum in zip(norms, momenta):
    m.momentum = momentum
  model.eval()
  return model


def assert_input_dependent(outputs, atol):
  """Rows of `outputs` (from different inputs) differ by more than 10x a comparison's tolerance."""
  outputs = np.asarray(outputs).reshape(-1, np.shape(outputs)[-1])
  assert np.abs(outputs - outputs[:1]).max() > 10 * atol
