"""EfficientNet-B0 in Flax NNX, written for XLA:CPU (the reactive agent's and ViNT's backbone).

The network is the standard B0 (Tan & Le 2019): a 3x3/2 stem, seven stages of MBConv blocks (1x1 expansion,
depthwise kxk, squeeze-excite, 1x1 projection, identity skip with drop-connect), a 1x1 head to 1280 channels,
swish everywhere, BatchNorm (eps 1e-3, torch momentum 0.01 = Flax 0.99). Random init by default, as ViNT does.
Inputs are NHWC floats of any size.

Three choices are made for the CPU (ANCHORS.md measured them; the numbers below are from this 2-core machine):
- depthwise convs are a sum of k*k shifted multiply-adds instead of a grouped convolution (XLA:CPU's grouped conv
  is ~10x slower, forward and backward), with a hand-written VJP: autodiff of the shift sum kept every strided
  window as a separate residual copy, and B0's forward+backward at batch 32 went from ~1.05 s to ~0.83 s with it.
  Even so the depthwise convs are about half of that time (their kernel gradient -- k*k reductions over the
  batch -- most of it), BatchNorm in training ~15-20% and squeeze-excite ~15%;
- pointwise (1x1) convs are plain dots over the channel axis (XLA routes them to YNNPACK; disabling YNNPACK's
  fusions made the training pass ~3x slower, so the defaults stay);
- for inference `fold_batchnorm` rewrites every conv+BN pair into a conv with a bias (no per-step normalisation).

On an accelerator the first choice is reversed: GPU and TPU kernels exist for grouped convolutions, and k*k
shifted copies of every activation are memory traffic they do not need, so `depthwise="auto"` (the default)
resolves to "shift" on CPU and "grouped" elsewhere when the model is built (`resolve_depthwise`). The trainer
records the resolved formulation in the run's config.json; both give equal values and gradients.

Padding. `padding_size=None` pads "SAME" for the actual input (at 64x85 the final map is 2x3). The public
efficientnet_pytorch library used by ViNT pads statically for its nominal 224x224 image instead (every stride-2
conv gets the pads a 224-wide input needs), which gives 2x2 at 64x85; `padding_size=(224, 224)` reproduces that
exactly, for imported checkpoints. Both pads agree whenever every stage's input has an even size.
"""
from __future__ import annotations

import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.models.layers import BatchNorm, Dense, compute_dtype, conv_im2col, init_normal, like, matmul
from broncho_jax.configs.model_configs import EfficientNetConfig  # noqa: F401  (re-exported: configs live apart from flax)

# The B0 stage table: (repeats, kernel, stride, expand ratio, in channels, out channels); SE ratio 0.25 everywhere.
B0_STAGES = (
    (1, 3, 1, 1, 32, 16),
    (2, 3, 2, 6, 16, 24),
    (2, 5, 2, 6, 24, 40),
    (3, 3, 2, 6, 40, 80),
    (3, 5, 1, 6, 80, 112),
    (4, 5, 2, 6, 112, 192),
    (1, 3, 1, 6, 192, 320),
)
SE_RATIO = 0.25
STEM_CHANNELS = 32
HEAD_CHANNELS = 1280


def round_filters(filters: int, width: float, divisor: int = 8) -> int:
  """Channels after the width multiplier, rounded to a multiple of 8 and never more than 10% down (the TF rule)."""
  if width == 1.0:
    return filters
  scaled = filters * width
  rounded = max(divisor, int(scaled + divisor / 2) // divisor * divisor)
  if rounded < 0.9 * scaled:
    rounded += divisor
  return int(rounded)


def round_repeats(repeats: int, depth: float) -> int:
  return int(math.ceil(depth * repeats))


def same_pads(size: int, kernel: int, stride: int) -> tuple[int, int]:
  """TF "SAME" pads for one axis (the extra pixel goes after), as XLA and efficientnet_pytorch compute them."""
  out = -(-size // stride)
  total = max((out - 1) * stride + kernel - size, 0)
  return total // 2, total - total // 2


def _window(xp: jax.Array, i: int, j: int, ho: int, wo: int, stride: int) -> jax.Array:
  """Tap (i, j) of a padded input: the (B, ho, wo, C) strided window a stride-`stride` kernel reads."""
  return jax.lax.slice(xp, (0, i, j, 0), (xp.shape[0], i + (ho - 1) * stride + 1, j + (wo - 1) * stride + 1,
                                          xp.shape[3]), (1, stride, stride, 1))


def _shift_sum(xp: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
  kh, kw, _ = kernel.shape
  ho = (xp.shape[1] - kh) // stride + 1
  wo = (xp.shape[2] - kw) // stride + 1
  out = None
  for i in range(kh):
    for j in range(kw):
      term = _window(xp, i, j, ho, wo, stride) * kernel[i, j]
      out = term if out is None else out + term
  return out


def _pad_hw(x: jax.Array, pads) -> jax.Array:
  return jnp.pad(x, ((0, 0), tuple(pads[0]), tuple(pads[1]), (0, 0)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _depthwise(x: jax.Array, kernel: jax.Array, stride: int, pads) -> jax.Array:
  return _shift_sum(_pad_hw(x, pads), kernel, stride)


def _depthwise_fwd(x, kernel, stride, pads):
  return _depthwise(x, kernel, stride, pads), (x, kernel)


def _depthwise_bwd(stride, pads, res, dy):
  """Hand-written backward. Autodiff of the shift sum stores every strided window as its own residual copy
  (k*k full-size tensors per layer); here the input gradient is one more shift sum (the transposed conv: dy
  dilated by the stride, the kernel flipped) and the kernel gradient reads the windows straight from x."""
  x, kernel = res
  kh, kw, _ = kernel.shape
  (pt, pb), (pl, pr) = pads
  h, w = x.shape[1:3]
  ho, wo = dy.shape[1:3]
  extra_h = h + pt + pb - ((ho - 1) * stride + kh)   # rows of the padded input no window reaches
  extra_w = w + pl + pr - ((wo - 1) * stride + kw)
  zero = jnp.zeros((), dy.dtype)
  dyp = jax.lax.pad(dy, zero, ((0, 0, 0), (kh - 1, kh - 1 + extra_h, stride - 1),
                               (kw - 1, kw - 1 + extra_w, stride - 1), (0, 0, 0)))
  dx = _shift_sum(dyp, kernel[::-1, ::-1], 1)[:, pt:pt + h, pl:pl + w]
  dk = _kernel_grad(_pad_hw(x, pads), dy, kh, kw, stride)
  return dx, dk


def _kernel_grad(xp: jax.Array, dy: jax.Array, kh: int, kw: int, stride: int) -> jax.Array:
  """dk[i, j, c] = sum over (b, h, w) of window (i, j) of xp times dy: one multiply-reduce per tap.

  A `lax.scan` over the taps, not k*k unrolled reductions: XLA:CPU materialises each strided window before
  its reduction and runs the unrolled ones concurrently, so k*k window copies compete for the cache; one tap
  at a time measured 3.5-5x faster (e.g. 44 -> 9 ms at (64, 16, 22, 144), k 5, stride 2).
  """
  b, _, _, c = xp.shape
  ho, wo = dy.shape[1:3]
  taps = np.stack(np.meshgrid(np.arange(kh), np.arange(kw), indexing="ij"), -1).reshape(-1, 2)

  def tap(_, ij):
    window = jax.lax.dynamic_slice(xp, (0, ij[0], ij[1], 0), (b, (ho - 1) * stride + 1, (wo - 1) * stride + 1, c))
    return None, jnp.sum(window[:, ::stride, ::stride] * dy, axis=(0, 1, 2))

  _, dk = jax.lax.scan(tap, None, jnp.asarray(taps, jnp.int32))
  return dk.reshape(kh, kw, c)


_depthwise.defvjp(_depthwise_fwd, _depthwise_bwd)


def depthwise_conv_shift(x: jax.Array, kernel: jax.Array, stride: int,
                         pads: Sequence[tuple[int, int]]) -> jax.Array:
  """Depthwise conv (x NHWC, kernel (kh, kw, C)) as a sum of kh*kw strided windows times per-channel taps.

  Equal to lax.conv_general_dilated with feature_group_count=C (values and gradients, see the tests), ~10x
  faster on XLA:CPU, whose grouped-conv kernels (forward and backward) are slow.
  """
  return _depthwise(x, kernel, int(stride), tuple(tuple(int(v) for v in p) for p in pads))


def depthwise_conv_grouped(x: jax.Array, kernel: jax.Array, stride: int,
                           pads: Sequence[tuple[int, int]]) -> jax.Array:
  """The reference depthwise conv: XLA's grouped convolution."""
  kh, kw, c = kernel.shape
  return jax.lax.conv_general_dilated(
      x, kernel.reshape(kh, kw, 1, c), (stride, stride), [tuple(p) for p in pads],
      dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=c)


DEPTHWISE = ("shift", "grouped", "auto")


def _backend() -> str:
  """The default backend's platform ("cpu", "gpu", "tpu"); a function so tests can pretend to be elsewhere."""
  return jax.default_backend()


def resolve_depthwise(depthwise: str) -> str:
  """The depthwise formulation to build: "auto" is "shift" on CPU (XLA:CPU's grouped conv is ~10x slower) and
  "grouped" on GPU/TPU (native depthwise kernels, no k*k shifted copies of the activation)."""
  if depthwise not in DEPTHWISE:
    raise ValueError(f"depthwise must be one of {DEPTHWISE}, got {depthwise!r}")
  if depthwise == "auto":
    return "shift" if _backend() == "cpu" else "grouped"
  return depthwise


FULL_CONV = ("lax", "im2col", "auto")


def resolve_full_conv(full_conv: str) -> str:
  """The formulation of a full kxk conv: "auto" is "im2col" (patches and one dot, layers.conv_im2col) on CPU,
  where XLA's conv is slow at few channels, and "lax" (XLA's convolution) on GPU/TPU, whose conv kernels
  need no k*k copy of the activation. B0's stem keeps "lax" (the `small` baseline runs as it was measured)."""
  if full_conv not in FULL_CONV:
    raise ValueError(f"full_conv must be one of {FULL_CONV}, got {full_conv!r}")
  if full_conv == "auto":
    return "im2col" if _backend() == "cpu" else "lax"
  return full_conv


def swish(x: jax.Array) -> jax.Array:
  return x * jax.nn.sigmoid(x)


class ConvBN(nnx.Module):
  """One convolution ("full" kxk, "pointwise" 1x1 as a dot, or "depthwise") followed by BatchNorm.

  `fold_batchnorm()` turns it into a conv with a bias and no BN; running-average outputs stay the same.
  `nominal_hw` is the input size the static pads are computed for (None: the actual input, i.e. SAME).
  `pad_rule` "same" follows TF/XLA; "symmetric" pads (k-1)//2 on both sides (torchvision, for MobileNetV2).
  """

  def __init__(self, cin: int, cout: int, kind: str, kernel: int = 1, stride: int = 1, *,
               bn_momentum: float, bn_eps: float, nominal_hw: tuple[int, int] | None = None,
               pad_rule: str = "same", depthwise: str = "shift", full_conv: str = "lax", rngs: nnx.Rngs):
    self.kind, self.k, self.stride, self.pad_rule = kind, kernel, stride, pad_rule
    self.depthwise = resolve_depthwise(depthwise)   # fixed at build time: the graph never asks the backend again
    self.full_conv = resolve_full_conv(full_conv)   # static, like depthwise: the parameters are the same
    self.nominal_hw = None if nominal_hw is None else tuple(int(v) for v in nominal_hw)
    # He-normal with fan-out, as the TF EfficientNet initialises its convs (the torch library leaves torch's default).
    if kind == "full":
      shape, fan_out = (kernel, kernel, cin, cout), kernel * kernel * cout
    elif kind == "pointwise":
      shape, fan_out = (cin, cout), cout
    elif kind == "depthwise":
      assert cin == cout, "depthwise convs keep the channel count"
      shape, fan_out = (kernel, kernel, cout), kernel * kernel
    else:
      raise ValueError(f"unknown conv kind {kind!r}")
    self.kernel = nnx.Param(init_normal(rngs, shape, math.sqrt(2.0 / fan_out)))
    self.bias: nnx.Param | None = nnx.data(None)   # data, not static: folding assigns a Param later
    self.kernel_transposed = False   # pointwise kernel stored (cout, cin): set only by policy_step's preparation
    self.kernel_scale: nnx.Param | None = nnx.data(None)   # per-output-channel scales of an int8 pointwise kernel
    self.bn: BatchNorm | None = BatchNorm(cout, bn_momentum, bn_eps)

  def pads(self, hw: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    if self.pad_rule == "symmetric":
      p = (self.k - 1) // 2
      return (p, p), (p, p)
    ref = hw if self.nominal_hw is None else self.nominal_hw
    return same_pads(ref[0], self.k, self.stride), same_pads(ref[1], self.k, self.stride)

  def __call__(self, x: jax.Array) -> jax.Array:
    w = self.kernel[...]
    if self.kind != "pointwise":   # matmul casts its own kernel (and leaves int8/bf16 inference kernels alone)
      w = like(w, x)
    if self.kind == "pointwise":
      y = matmul(x, w, self.kernel_transposed, None if self.kernel_scale is None else self.kernel_scale[...])
    elif self.kind == "depthwise":
      conv = depthwise_conv_shift if self.depthwise == "shift" else depthwise_conv_grouped
      y = conv(x, w, self.stride, self.pads(x.shape[1:3]))
    elif self.full_conv == "im2col":
      y = conv_im2col(x, w, self.stride, self.pads(x.shape[1:3]))
    else:
      y = jax.lax.conv_general_dilated(x, w, (self.stride, self.stride), self.pads(x.shape[1:3]),
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"))
    if self.bn is not None:
      return self.bn(y)
    return y + like(self.bias[...], y)

  def fold_batchnorm(self) -> None:
    """Folds the BN running statistics into the kernel (scales the output-channel axis) and a bias."""
    if self.bn is None:
      return
    if self.kernel_transposed:
      raise ValueError("fold BatchNorm before transposing the kernel: folding scales the last (output) axis")
    bn = self.bn
    scale = bn.scale[...] * jax.lax.rsqrt(bn.var[...] + bn.epsilon)
    self.kernel = nnx.Param(self.kernel[...] * scale)   # output channels are the last axis for every kind
    self.bias = nnx.Param(bn.bias[...] - bn.mean[...] * scale)
    self.bn = None


class MBConv(nnx.Module):
  """Mobile inverted bottleneck with squeeze-excite (the EfficientNet block)."""

  def __init__(self, cin: int, cout: int, kernel: int, stride: int, expand: int, drop_rate: float,
               nominal_hw: tuple[int, int] | None, cfg: EfficientNetConfig, *, rngs: nnx.Rngs):
    mid = cin * expand
    bn = dict(bn_momentum=cfg.bn_momentum, bn_eps=cfg.bn_eps)
    self.expand = ConvBN(cin, mid, "pointwise", rngs=rngs, **bn) if expand != 1 else None
    self.dw = ConvBN(mid, mid, "depthwise", kernel, stride, nominal_hw=nominal_hw, depthwise=cfg.depthwise,
                     rngs=rngs, **bn)
    squeezed = max(1, int(cin * SE_RATIO))   # from the block's input width, as in the reference
    self.se_reduce = Dense(mid, squeezed, rngs=rngs)
    self.se_expand = Dense(squeezed, mid, rngs=rngs)
    self.project = ConvBN(mid, cout, "pointwise", rngs=rngs, **bn)
    self.skip = stride == 1 and cin == cout
    # Drop-connect drops the whole residual branch per sample (stochastic depth), hence the broadcast mask.
    self.drop = (nnx.Dropout(drop_rate, broadcast_dims=(1, 2, 3), rngs=rngs)
                 if self.skip and drop_rate > 0 else None)

  def __call__(self, x: jax.Array) -> jax.Array:
    h = swish(self.expand(x)) if self.expand is not None else x
    h = swish(self.dw(h))
    s = swish(self.se_reduce(jnp.mean(h, axis=(1, 2))))
    h = h * jax.nn.sigmoid(self.se_expand(s))[:, None, None, :]
    h = self.project(h)
    if not self.skip:
      return h
    if self.drop is not None:
      h = self.drop(h)
    return x + h


class EfficientNet(nnx.Module):
  """The B0 feature extractor: `__call__` returns the head's (B, h, w, 1280*width) map, `features` its mean."""

  def __init__(self, cfg: EfficientNetConfig = EfficientNetConfig(), *, rngs: nnx.Rngs):
    self.cfg = cfg
    bn = dict(bn_momentum=cfg.bn_momentum, bn_eps=cfg.bn_eps)
    hw = cfg.padding_size
    stem = round_filters(STEM_CHANNELS, cfg.width)
    self.stem = ConvBN(cfg.in_channels, stem, "full", 3, 2, nominal_hw=hw, rngs=rngs, **bn)
    hw = _down(hw, 2)
    plan = []
    cin = stem
    for repeats, k, s, e, _, cout in B0_STAGES:
      cout = round_filters(cout, cfg.width)
      for r in range(round_repeats(repeats, cfg.depth)):
        plan.append((cin if r == 0 else cout, cout, k, s if r == 0 else 1, e))
      cin = cout
    blocks = []
    for idx, (bi, bo, k, s, e) in enumerate(plan):
      blocks.append(MBConv(bi, bo, k, s, e, cfg.drop_connect_rate * idx / len(plan), hw, cfg, rngs=rngs))
      hw = _down(hw, s)
    self.blocks = nnx.List(blocks)
    self.out_channels = round_filters(HEAD_CHANNELS, cfg.width)
    self.head = ConvBN(cin, self.out_channels, "pointwise", rngs=rngs, **bn)

  def __call__(self, x: jax.Array) -> jax.Array:
    x = swish(self.stem(x.astype(compute_dtype(self.cfg.dtype))))
    for block in self.blocks:
      x = block(x)
    return swish(self.head(x))

  def features(self, x: jax.Array) -> jax.Array:
    """Global-average-pooled features (B, out_channels)."""
    return jnp.mean(self(x), axis=(1, 2))


def _down(hw: tuple[int, int] | None, stride: int) -> tuple[int, int] | None:
  return None if hw is None else (-(-hw[0] // stride), -(-hw[1] // stride))


def fold_batchnorm(model: nnx.Module) -> nnx.Module:
  """A copy of `model` with every ConvBN folded (inference only: BN then uses its running statistics)."""
  folded = nnx.clone(model)
  for _, module in nnx.iter_modules(folded):
    if isinstance(module, ConvBN):
      module.fold_batchnorm()
  folded.eval()
  return folded
