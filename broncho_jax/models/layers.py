"""Small NNX layers shared by the policy networks: Dense, LayerNorm, BatchNorm and host-side initialisation.

Why not nnx.Linear/LayerNorm/BatchNorm: their initialisers run as eager JAX ops, and every new parameter shape
compiles its own little XLA program (a truncated normal, a zeros). On this 2-core machine that made building the
paper network take ~30 s and the tiny test network ~40 s. Here initial values are drawn with numpy from a seed
taken from the module's `nnx.Rngs` and placed with `jax.device_put`, which compiles nothing; under abstract
tracing (`nnx.eval_shape`, jit) the same draws fall back to jax.random, so shapes agree everywhere.

`Dense` and `pointwise` also carry the inference precision switch: a bfloat16 kernel is multiplied with bf16 inputs
and float32 accumulation (the streaming step halves the weight bytes it streams from memory per control cycle).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


def _host_rng(rngs: nnx.Rngs) -> np.random.Generator | jax.Array:
  key = rngs.params()
  if isinstance(key, jax.core.Tracer):
    return key
  return np.random.default_rng(np.asarray(jax.random.key_data(key)).astype(np.uint64))


def init_normal(rngs: nnx.Rngs, shape: tuple[int, ...], std: float) -> jax.Array:
  rng = _host_rng(rngs)
  if isinstance(rng, jax.Array):
    return jax.random.normal(rng, shape, jnp.float32) * std
  return jax.device_put(rng.standard_normal(shape, dtype=np.float32) * np.float32(std))


def init_uniform(rngs: nnx.Rngs, shape: tuple[int, ...], bound: float) -> jax.Array:
  rng = _host_rng(rngs)
  if isinstance(rng, jax.Array):
    return jax.random.uniform(rng, shape, jnp.float32, -bound, bound)
  return jax.device_put(rng.uniform(-bound, bound, shape).astype(np.float32))


def constant(shape: tuple[int, ...], value: float) -> jax.Array:
  return jax.device_put(np.full(shape, value, np.float32))


def matmul(x: jax.Array, w: jax.Array) -> jax.Array:
  """x @ w over the last axis; a bf16 kernel takes bf16 inputs and accumulates in float32."""
  if w.dtype == x.dtype:
    return x @ w
  return jnp.dot(x.astype(w.dtype), w, preferred_element_type=jnp.float32)


class Dense(nnx.Module):
  """torch.nn.Linear's init (uniform +-1/sqrt(fan_in) for kernel and bias), kernel stored (in, out)."""

  def __init__(self, din: int, dout: int, *, rngs: nnx.Rngs):
    bound = 1.0 / math.sqrt(din)
    self.in_features, self.out_features = din, dout
    self.kernel = nnx.Param(init_uniform(rngs, (din, dout), bound))
    self.bias = nnx.Param(init_uniform(rngs, (dout,), bound))

  def __call__(self, x: jax.Array) -> jax.Array:
    return matmul(x, self.kernel[...]) + self.bias[...]


class LayerNorm(nnx.Module):

  def __init__(self, dim: int, epsilon: float = 1e-5):
    self.epsilon = epsilon
    self.scale = nnx.Param(constant((dim,), 1.0))
    self.bias = nnx.Param(constant((dim,), 0.0))

  def __call__(self, x: jax.Array) -> jax.Array:
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + self.epsilon) * self.scale[...] + self.bias[...]


class BatchNorm(nnx.Module):
  """BatchNorm over every axis but the last. `model.eval()` / `.train()` flip `use_running_average` (as nnx's).

  Training normalises with the biased batch variance and updates the running statistics with
  `momentum` (Flax convention: running = momentum * running + (1 - momentum) * batch; torch 0.01 = ours 0.99).
  """

  def __init__(self, dim: int, momentum: float, epsilon: float):
    self.momentum, self.epsilon = momentum, epsilon
    self.use_running_average = False
    self.scale = nnx.Param(constant((dim,), 1.0))
    self.bias = nnx.Param(constant((dim,), 0.0))
    self.mean = nnx.BatchStat(constant((dim,), 0.0))
    self.var = nnx.BatchStat(constant((dim,), 1.0))

  def __call__(self, x: jax.Array) -> jax.Array:
    if self.use_running_average:
      mean, var = self.mean[...], self.var[...]
    else:
      axes = tuple(range(x.ndim - 1))
      # One pass for both moments (E[x], E[x^2]) so XLA reads the activation once; clamp the round-off.
      mean = jnp.mean(x, axis=axes)
      var = jnp.maximum(jnp.mean(jnp.square(x), axis=axes) - jnp.square(mean), 0.0)
      m = self.momentum
      self.mean[...] = m * self.mean[...] + (1 - m) * jax.lax.stop_gradient(mean)
      self.var[...] = m * self.var[...] + (1 - m) * jax.lax.stop_gradient(var)
    inv = jax.lax.rsqrt(var + self.epsilon) * self.scale[...]
    return x * inv + (self.bias[...] - mean * inv)
