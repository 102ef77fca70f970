"""Small NNX layers shared by the policy networks: Dense, LayerNorm, BatchNorm and host-side initialisation.

Why not nnx.Linear/LayerNorm/BatchNorm: their initialisers run as eager JAX ops, and every new parameter shape
compiles its own little XLA program (a truncated normal, a zeros). On this 2-core machine that made building the
paper network take ~30 s and the tiny test network ~40 s. Here initial values are drawn with numpy from a seed
taken from the module's `nnx.Rngs` and placed with `jax.device_put`, which compiles nothing; under abstract
tracing (`nnx.eval_shape`, jit) the same draws fall back to jax.random, so shapes agree everywhere.

`Dense` and `pointwise` also carry the inference switches of the streaming step (policy_step.stream_params): kernels
stored (out, in), a bfloat16 kernel (bf16 inputs, float32 accumulation), and for Dense an int8 kernel with dynamic
int8 activations; a batch-1 control cycle is bound by the weight bytes it streams from memory.

Mixed precision (`dtype="bfloat16"` in a model config): a model casts its input to the compute dtype once, and
every layer here follows the dtype of the activations it meets: float32 parameters are cast to bfloat16 where
they are used (`like`), so parameters, their gradients and the optimizer state stay float32 while the dots and
convolutions run in bfloat16. Normalisation statistics are computed in float32 (E[x^2] - E[x]^2 in bfloat16
cancels to noise) and applied in the activations' dtype. With float32 activations nothing changes.
"""
from __future__ import annotations

import functools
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


COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def compute_dtype(name: str) -> jnp.dtype:
  """The compute dtype a model config names. float16 is left out: without loss scaling its gradients underflow."""
  if name not in COMPUTE_DTYPES:
    raise ValueError(f"unknown compute dtype {name!r}; use one of {sorted(COMPUTE_DTYPES)}")
  return COMPUTE_DTYPES[name]


def like(p: jax.Array, x: jax.Array) -> jax.Array:
  """`p` (a parameter or constant) in the dtype of activation `x` when `x` is lower-precision float: a float32
  parameter meeting bfloat16 activations is used in bfloat16 (its gradient flows back to float32 through the
  cast); otherwise `p` unchanged, so int8/bf16 inference kernels and float32 models keep their paths."""
  if x.dtype == jnp.bfloat16 and p.dtype == jnp.float32:
    return p.astype(x.dtype)
  return p


def matmul(x: jax.Array, w: jax.Array, transposed: bool = False, scale: jax.Array | None = None) -> jax.Array:
  """x @ w over the last axis, w stored (in, out), or (out, in) when `transposed`.

  - a bf16 kernel takes bf16 inputs and accumulates in float32;
  - an int8 kernel (with `scale`, one float per output channel) is dynamic int8 quantisation as in
    torch.ao's `quantize_dynamic`: each row of x is scaled by its own absmax to int8, the dot accumulates
    in int32, and the result is rescaled by both scales.
  The (out, in) layout is for inference with few rows (a batch-1 control step: 3 tokens, or the 6 pixels of
  EfficientNet's last stage): XLA:CPU's dot for a skinny left operand streams an (out, in) kernel about 1.3x
  (float32) to 1.6x (bfloat16) faster than an (in, out) one (`broncho bench policy` measures the step).
  """
  dims = (((x.ndim - 1,), (1 if transposed else 0,)), ((), ()))
  if w.dtype == jnp.int8:
    if scale is None:
      raise ValueError("an int8 kernel needs its per-output-channel scale")
    x_scale = jnp.maximum(jnp.max(jnp.abs(x), axis=-1, keepdims=True), 1e-12) / 127.0
    xq = jnp.clip(jnp.round(x / x_scale), -127, 127).astype(jnp.int8)
    if math.prod(x.shape[:-1]) == 1:
      # XLA:CPU has no int8 matrix-vector dot: with one row it widens the whole kernel to int32 first (~2x
      # slower than float32). A zero second row keeps the native int8 dot.
      xq = jnp.pad(xq.reshape(1, -1), ((0, 1), (0, 0)))
      acc = jax.lax.dot_general(xq, w, (((1,), dims[0][1]), ((), ())), preferred_element_type=jnp.int32)
      acc = acc[:1].reshape(x.shape[:-1] + acc.shape[-1:])
    else:
      acc = jax.lax.dot_general(xq, w, dims, preferred_element_type=jnp.int32)
    return acc.astype(jnp.float32) * x_scale * scale
  w = like(w, x)
  if w.dtype == x.dtype:
    return jax.lax.dot_general(x, w, dims)
  return jax.lax.dot_general(x.astype(w.dtype), w, dims, preferred_element_type=jnp.float32)


def conv_im2col(x: jax.Array, kernel: jax.Array, stride: int,
                pads: tuple[tuple[int, int], tuple[int, int]]) -> jax.Array:
  """A full kxk convolution (x NHWC, kernel HWIO) as patch extraction and one dot: the k*k strided windows of
  the padded input side by side on the channel axis ((i, j, c) order, the kernel's reshaped to (k*k*cin, cout)).

  Why: XLA:CPU's convolution is slow at few channels (3-96 here: the `cpu` variant's encoder); a dot of
  (N*ho*wo, k*k*cin) by (k*k*cin, cout) goes to the fast matmul path. Its gradient is written by hand
  (`_conv_im2col_bwd`): autodiff of the k*k strided slices scatters them back with one select per tap over the
  whole input, and of the `cpu` encoder's train step that, with the patch concatenation, was a quarter
  (profiled). Equal to lax.conv_general_dilated (values and gradients: tests/models/test_conv_encoder.py).
  """
  pads = (tuple(int(p) for p in pads[0]), tuple(int(p) for p in pads[1]))
  return _conv_im2col(x, kernel, int(stride), pads, tuple(x.shape[1:3]))


def _patches(x: jax.Array, k: int, stride: int, pads) -> jax.Array:
  """(N, ho, wo, k*k*cin): the k*k strided windows of the padded input side by side, (i, j, c) order. (A
  reshape into stride x stride blocks, possible where stride >= k, was slower in the `cpu` train step: XLA's
  transpose of 3- or 6-channel blocks.)"""
  xp = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
  n, h, w, c = xp.shape
  ho, wo = (h - k) // stride + 1, (w - k) // stride + 1
  cols = [jax.lax.slice(xp, (0, i, j, 0), (n, i + (ho - 1) * stride + 1, j + (wo - 1) * stride + 1, c),
                        (1, stride, stride, 1)) for i in range(k) for j in range(k)]
  return jnp.concatenate(cols, axis=-1)


def _col2im(dpatch: jax.Array, k: int, stride: int, pads, hw: tuple[int, int]) -> jax.Array:
  """The input gradient from the patches' (N, ho, wo, k, k, cin), by output phase: padded row u = s*o + i
  gets tap i of window o, so the rows u = a (mod s) sum the taps i = a + s*q shifted by q. Each phase is a
  few shifted adds of whole slabs, and the s*s phase maps interleave into the padded input (one transpose)."""
  n, ho, wo, _, _, c = dpatch.shape
  extra = (k - 1) // stride   # the largest shift q
  phases = []
  for a in range(stride):
    row = []
    for b in range(stride):
      z = jnp.zeros((n, ho + extra, wo + extra, c), dpatch.dtype)
      for i in range(a, k, stride):
        for j in range(b, k, stride):
          qi, qj = (i - a) // stride, (j - b) // stride
          z = z + jnp.pad(dpatch[:, :, :, i, j], ((0, 0), (qi, extra - qi), (qj, extra - qj), (0, 0)))
      row.append(z)
    phases.append(jnp.stack(row, axis=3))                          # (N, H', W', s_b, c)
  full = jnp.stack(phases, axis=2).reshape(n, (ho + extra) * stride, (wo + extra) * stride, c)
  hp, wp = hw[0] + sum(pads[0]), hw[1] + sum(pads[1])
  full = jnp.pad(full, ((0, 0), (0, max(hp - full.shape[1], 0)), (0, max(wp - full.shape[2], 0)), (0, 0)))
  return full[:, pads[0][0]:pads[0][0] + hw[0], pads[1][0]:pads[1][0] + hw[1]]


def _conv_im2col_fwd(x, kernel, stride, pads, hw):
  k, _, cin, cout = kernel.shape
  patches = _patches(x, k, stride, pads)
  return matmul(patches, kernel.reshape(k * k * cin, cout)), (patches, kernel)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_im2col(x, kernel, stride, pads, hw):
  return _conv_im2col_fwd(x, kernel, stride, pads, hw)[0]   # the residuals are dead code outside a gradient


def _conv_im2col_bwd(stride, pads, hw, res, dy):
  patches, kernel = res
  k, _, cin, cout = kernel.shape
  n, ho, wo, kk = patches.shape
  dy = dy.astype(patches.dtype)
  dkernel = jax.lax.dot_general(patches.reshape(-1, kk), dy.reshape(-1, cout), (((0,), (0,)), ((), ())),
                                preferred_element_type=jnp.float32)
  dpatch = jax.lax.dot_general(dy, kernel.astype(dy.dtype).reshape(kk, cout), (((3,), (1,)), ((), ())))
  dx = _col2im(dpatch.reshape(n, ho, wo, k, k, cin), k, stride, pads, hw)
  return dx, dkernel.reshape(kernel.shape).astype(kernel.dtype)


_conv_im2col.defvjp(_conv_im2col_fwd, _conv_im2col_bwd)


def quantize_int8(w: jax.Array, transposed: bool) -> tuple[jax.Array, jax.Array]:
  """Symmetric per-output-channel int8 kernel and its float32 scales (for `matmul`)."""
  w = jnp.asarray(w, jnp.float32)
  amax = jnp.max(jnp.abs(w), axis=1 if transposed else 0)
  scale = jnp.maximum(amax, 1e-12) / 127.0
  q = jnp.round(w / (scale[:, None] if transposed else scale[None, :]))
  return jnp.clip(q, -127, 127).astype(jnp.int8), scale


class Dense(nnx.Module):
  """torch.nn.Linear's init (uniform +-1/sqrt(fan_in) for kernel and bias), kernel stored (in, out)."""

  def __init__(self, din: int, dout: int, *, rngs: nnx.Rngs):
    bound = 1.0 / math.sqrt(din)
    self.in_features, self.out_features = din, dout
    self.kernel = nnx.Param(init_uniform(rngs, (din, dout), bound))
    self.bias = nnx.Param(init_uniform(rngs, (dout,), bound))
    self.kernel_transposed = False   # (out, in) storage: set only by inference preparation (policy_step)
    self.kernel_scale: nnx.Param | None = nnx.data(None)   # per-output-channel scales of an int8 kernel

  def __call__(self, x: jax.Array) -> jax.Array:
    scale = None if self.kernel_scale is None else self.kernel_scale[...]
    y = matmul(x, self.kernel[...], self.kernel_transposed, scale)
    return y + like(self.bias[...], y)


class LayerNorm(nnx.Module):

  def __init__(self, dim: int, epsilon: float = 1e-5):
    self.epsilon = epsilon
    self.scale = nnx.Param(constant((dim,), 1.0))
    self.bias = nnx.Param(constant((dim,), 0.0))

  def __call__(self, x: jax.Array) -> jax.Array:
    xf = x.astype(jnp.float32)   # statistics in float32 (a no-op for float32 activations)
    mean = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
    y = (xf - mean) * jax.lax.rsqrt(var + self.epsilon) * self.scale[...] + self.bias[...]
    return y.astype(x.dtype)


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
      # In float32 whatever the activations' dtype (the cast is a no-op for float32 ones).
      xf = x.astype(jnp.float32)
      mean = jnp.mean(xf, axis=axes)
      var = jnp.maximum(jnp.mean(jnp.square(xf), axis=axes) - jnp.square(mean), 0.0)
      m = self.momentum
      self.mean[...] = m * self.mean[...] + (1 - m) * jax.lax.stop_gradient(mean)
      self.var[...] = m * self.var[...] + (1 - m) * jax.lax.stop_gradient(var)
    inv = jax.lax.rsqrt(var + self.epsilon) * self.scale[...]
    return x * like(inv, x) + like(self.bias[...] - mean * inv, x)
