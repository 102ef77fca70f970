"""MobileNetV2 features in Flax NNX (GNM's encoder), sharing EfficientNet's CPU-friendly conv building blocks.

torchvision's layout, which GNM's `MobileNetEncoder` modifies only in the number of stacked input frames:
a 3x3/2 stem, 17 inverted-residual blocks (1x1 expansion + ReLU6, depthwise 3x3 + ReLU6, linear 1x1 projection,
identity skip when shape allows) and a 1x1 conv to 1280 channels + ReLU6. BatchNorm uses torch's defaults
(eps 1e-5, momentum 0.1 = Flax 0.9) and convs pad (k-1)//2 on every side, as torchvision does (not "SAME"),
so imported GNM weights see the same pixels.
"""
from __future__ import annotations


import jax
import jax.numpy as jnp
from flax import nnx

from broncho_jax.models.efficientnet import ConvBN
from broncho_jax.models.layers import compute_dtype
from broncho_jax.configs.model_configs import MobileNetConfig  # noqa: F401  (re-exported: configs live apart from flax)

# (expand ratio t, channels c, repeats n, first stride s), torchvision's inverted_residual_setting.
V2_SETTING = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)


def make_divisible(v: float, divisor: int = 8) -> int:
  """torchvision's channel rounding: nearest multiple of 8, never more than 10% below v."""
  new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
  if new_v < 0.9 * v:
    new_v += divisor
  return new_v


def relu6(x: jax.Array) -> jax.Array:
  return jnp.clip(x, 0.0, 6.0)


class InvertedResidual(nnx.Module):

  def __init__(self, cin: int, cout: int, stride: int, expand: int, cfg: MobileNetConfig, *, rngs: nnx.Rngs):
    hidden = int(round(cin * expand))
    conv = dict(bn_momentum=cfg.bn_momentum, bn_eps=cfg.bn_eps, pad_rule="symmetric", rngs=rngs)
    self.expand = ConvBN(cin, hidden, "pointwise", **conv) if expand != 1 else None
    self.dw = ConvBN(hidden, hidden, "depthwise", 3, stride, depthwise=cfg.depthwise, **conv)
    self.project = ConvBN(hidden, cout, "pointwise", **conv)
    self.skip = stride == 1 and cin == cout

  def __call__(self, x: jax.Array) -> jax.Array:
    h = relu6(self.expand(x)) if self.expand is not None else x
    h = self.project(relu6(self.dw(h)))
    return x + h if self.skip else h


class MobileNetV2(nnx.Module):
  """`__call__` returns the (B, h, w, 1280) feature map; `features` its global average."""

  def __init__(self, cfg: MobileNetConfig = MobileNetConfig(), *, rngs: nnx.Rngs):
    self.cfg = cfg
    conv = dict(bn_momentum=cfg.bn_momentum, bn_eps=cfg.bn_eps, pad_rule="symmetric", rngs=rngs)
    cin = make_divisible(32 * cfg.width)
    self.out_channels = make_divisible(1280 * max(1.0, cfg.width))
    self.stem = ConvBN(cfg.in_channels, cin, "full", 3, 2, **conv)
    blocks = []
    for t, c, n, s in V2_SETTING:
      cout = make_divisible(c * cfg.width)
      for i in range(n):
        blocks.append(InvertedResidual(cin, cout, s if i == 0 else 1, t, cfg, rngs=rngs))
        cin = cout
    self.blocks = nnx.List(blocks)
    self.head = ConvBN(cin, self.out_channels, "pointwise", **conv)

  def __call__(self, x: jax.Array) -> jax.Array:
    x = relu6(self.stem(x.astype(compute_dtype(self.cfg.dtype))))
    for block in self.blocks:
      x = block(x)
    return relu6(self.head(x))

  def features(self, x: jax.Array) -> jax.Array:
    return jnp.mean(self(x), axis=(1, 2))
