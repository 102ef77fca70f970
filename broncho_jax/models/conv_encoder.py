"""A small per-frame convolutional encoder: the CPU-trainable stand-in for EfficientNet-B0 in the reactive agent.

Why it exists: on this 2-core CPU the `small` B0 agent trains at ~60 samples/s, so the hundreds of thousands of
simulator states a closed-loop pilot needs would take days. A few plain 3x3 convolutions (BatchNorm, ReLU; the
`cpu` variant: 24/48/96 channels at strides 4/2/2) train several times faster (`broncho bench train` times
both variants in one process), and a conv net of this size read its goal at bifurcations on the
branch-contrast probe of ../shared/ANCHORS.md. The stride-4 stem is where most of the speed comes from: a
64x85 frame of tubular walls carries little detail at full resolution.

Unlike B0's head, the final feature map is *flattened*, not averaged: which way to bend is where the dark lumen
sits in the frame, and a global average throws position away. At the 64x85 control frame and strides 4/2/2
the map is 4x6, so the flattened features are 4*6*C; the agent's projection (`obs_proj`/`goal_proj`) turns
them into one token.

The layers are the B0 code's `ConvBN` ("full" kind), so the streaming step's preparation (BatchNorm folding,
transposed/bf16/int8 kernels where they are dots) and the bundle export work unchanged.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from broncho_jax.constants import FRAME_HW
from broncho_jax.models.efficientnet import ConvBN


def _out_size(n: int, stride: int) -> int:
  return -(-n // stride)   # SAME padding: ceil(n / stride)


class ConvEncoder(nnx.Module):
  """`features(x (N, H, W, C)) -> (N, out_channels)`: len(channels) conv stages, each 3x3 with its stride.

  `hw` is the frame size the flattened feature width is computed for (the control frame by default); other
  sizes are refused by the projection that follows, with the shapes in the error. `conv` is how the convs
  are computed (`efficientnet.resolve_full_conv`: "auto" is im2col on CPU, XLA's conv elsewhere); it changes
  no parameter and no value beyond float round-off.
  """

  def __init__(self, in_channels: int, channels: tuple[int, ...], strides: tuple[int, ...], *,
               pool: str = "flatten", hw: tuple[int, int] = FRAME_HW, bn_momentum: float = 0.99,
               bn_eps: float = 1e-3, conv: str = "auto", rngs: nnx.Rngs):
    if len(channels) != len(strides) or not channels:
      raise ValueError(f"cnn_channels {channels} and cnn_strides {strides} must be non-empty and of equal length")
    if pool not in ("flatten", "mean"):
      raise ValueError(f"cnn_pool must be 'flatten' or 'mean', not {pool!r}")
    self.pool = pool
    cin, (h, w) = in_channels, hw
    layers = []
    for c, s in zip(channels, strides):
      layers.append(ConvBN(cin, c, "full", 3, s, bn_momentum=bn_momentum, bn_eps=bn_eps, full_conv=conv,
                           rngs=rngs))
      cin, h, w = c, _out_size(h, s), _out_size(w, s)
    self.layers = nnx.List(layers)
    self.map_hw = (h, w)
    self.out_channels = cin * h * w if pool == "flatten" else cin

  def __call__(self, x: jax.Array) -> jax.Array:
    for layer in self.layers:
      x = jax.nn.relu(layer(x))
    return x

  def features(self, x: jax.Array) -> jax.Array:
    fmap = self(x)
    if self.pool == "mean":
      return jnp.mean(fmap, axis=(1, 2))
    if fmap.shape[1:3] != self.map_hw:
      raise ValueError(f"frames of {x.shape[1:3]} give a {fmap.shape[1:3]} feature map; the encoder was built "
                       f"for {self.map_hw} (frames of {FRAME_HW})")
    return fmap.reshape(fmap.shape[0], -1)
