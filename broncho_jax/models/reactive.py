"""The short-term reactive agent: ViNT's network with a 7-way action classifier (paper, "Short-term Reactive Agent").

  obs frames o_{i-P..i} --EfficientNet-B0 (or the CPU conv encoder)--> pool -> dropout -> Linear(1280, d)  \
  goal (early: [o_i, v_j] 6 ch; late: v_j alone) --B0--> pool -> dropout -> Linear -> tokens (P+2, d) + sinusoid
  -> L pre-LN transformer layers (exact GELU, packed q/k/v, full or causal mask) -> flatten
  -> Linear(S*d, d) -> 256 -> 128 -> 64 -> 32 (ReLU after each, as ViNT) -> Linear(32, 7) logits (actions.Action).

ViNT's distance and waypoint heads are replaced by the classifier; "switch" stands in for the distance head.
The forward is split into `encode_obs` / `encode_goal` / `decide` so that the streaming policy step
(policy_step.py) reuses exactly these pieces and caches embeddings between control cycles.

Inputs are NHWC floats in [0, 1] (uint8 is accepted and scaled); `normalize=True` applies ImageNet mean/std
inside the model, as ViNT's data transform does. Observation history is ordered oldest first; at the start of an
episode the history is padded by repeating the first frame (the streaming step does the same).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.models.conv_encoder import AlexNetEncoder, ConvEncoder
from broncho_jax.models.efficientnet import EfficientNet
from broncho_jax.models.layers import Dense, LayerNorm, compute_dtype, like
from broncho_jax.configs.model_configs import AUX_DIMS, VARIANTS, ReactiveConfig, reactive_config  # noqa: F401  (re-exported: configs live apart from flax)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def prepare_images(images: jax.Array, normalize: bool) -> jax.Array:
  """uint8 or [0, 1] float RGB (..., 3k channels: k stacked frames) -> float32, optionally ImageNet-normalised."""
  if images.dtype == jnp.uint8:
    images = images.astype(jnp.float32) / 255.0
  if normalize:
    # Tiled per stacked frame, so the same constants serve [frame, goal] and GNM's frame stacks.
    c = images.shape[-1]
    mean = jnp.tile(jnp.asarray(IMAGENET_MEAN, images.dtype), c // 3)
    std = jnp.tile(jnp.asarray(IMAGENET_STD, images.dtype), c // 3)
    images = (images - mean) / std
  return images


def sinusoidal_positions(seq_len: int, dim: int) -> np.ndarray:
  """ViNT's fixed positions: sin on even channels, cos on odd ones, frequencies 10000^(-2i/d)."""
  pos = np.arange(seq_len, dtype=np.float32)[:, None]
  div = np.exp(np.arange(0, dim, 2, dtype=np.float32) * (-math.log(10000.0) / dim))
  pe = np.zeros((seq_len, dim), np.float32)
  pe[:, 0::2] = np.sin(pos * div)
  pe[:, 1::2] = np.cos(pos * div)
  return pe


class EncoderLayer(nnx.Module):
  """torch.nn.TransformerEncoderLayer(norm_first=True, activation="gelu"): pre-LN, eps 1e-5, exact GELU."""

  def __init__(self, d: int, heads: int, ff: int, dropout: float, *, rngs: nnx.Rngs):
    self.heads = heads
    self.norm1 = LayerNorm(d, epsilon=1e-5)
    self.qkv = Dense(d, 3 * d, rngs=rngs)   # one dot for q, k, v, like torch's packed in_proj
    self.out = Dense(d, d, rngs=rngs)
    self.norm2 = LayerNorm(d, epsilon=1e-5)
    self.ff1 = Dense(d, ff, rngs=rngs)
    self.ff2 = Dense(ff, d, rngs=rngs)
    self.attn_drop = nnx.Dropout(dropout, rngs=rngs)
    self.drop1 = nnx.Dropout(dropout, rngs=rngs)
    self.drop_ff = nnx.Dropout(dropout, rngs=rngs)
    self.drop2 = nnx.Dropout(dropout, rngs=rngs)

  def __call__(self, x: jax.Array, mask: jax.Array | None) -> jax.Array:
    b, s, d = x.shape
    qkv = self.qkv(self.norm1(x)).reshape(b, s, 3, self.heads, d // self.heads)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    logits = jnp.einsum("bqhc,bkhc->bhqk", q, k) / math.sqrt(d // self.heads)
    if mask is not None:
      logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
    # Softmax in float32 (its sum of exponentials is where bfloat16 loses most), weights back in x's dtype.
    weights = self.attn_drop(jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(x.dtype))
    attn = jnp.einsum("bhqk,bkhc->bqhc", weights, v).reshape(b, s, d)
    x = x + self.drop1(self.out(attn))
    h = self.drop_ff(jax.nn.gelu(self.ff1(self.norm2(x)), approximate=False))
    return x + self.drop2(self.ff2(h))


class ActionHead(nnx.Module):
  """Positions + transformer + ViNT's flatten-MLP + the 7-way classifier: tokens (B, S, d) -> logits (B, A)."""

  def __init__(self, cfg: ReactiveConfig, *, rngs: nnx.Rngs):
    d, s = cfg.d_model, cfg.seq_len
    self.causal = cfg.mask == "causal"
    if cfg.mask not in ("full", "causal"):
      raise ValueError(f"mask must be 'full' or 'causal', not {cfg.mask!r}")
    self.positions = nnx.Variable(jax.device_put(sinusoidal_positions(s, d)))   # a buffer, not trained
    self.layers = nnx.List([EncoderLayer(d, cfg.num_heads, cfg.ff_dim, cfg.dropout, rngs=rngs)
                            for _ in range(cfg.num_layers)])
    dims = (s * d, d) + tuple(cfg.mlp_dims)
    self.mlp = nnx.List([Dense(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])])
    self.logits = Dense(dims[-1], cfg.num_actions, rngs=rngs)

  def features(self, tokens: jax.Array) -> jax.Array:
    """(B, S, d) tokens -> (B, mlp_dims[-1]): the last hidden layer, which the classifier (and ViNT's distance
    head, here the auxiliary heads) read."""
    b, s, _ = tokens.shape
    x = tokens + like(self.positions[...][:s], tokens)
    mask = jnp.tril(jnp.ones((s, s), bool)) if self.causal else None
    for layer in self.layers:
      x = layer(x, mask)
    x = x.reshape(b, -1)
    for linear in self.mlp:
      x = jax.nn.relu(linear(x))
    return x

  def __call__(self, tokens: jax.Array) -> jax.Array:
    return self.logits(self.features(tokens)).astype(jnp.float32)   # the loss (and the runtime) see float32


def build_encoder(cfg: ReactiveConfig, in_channels: int, rngs: nnx.Rngs) -> nnx.Module:
  """The per-frame encoder the config names; either has `features(x) -> (N, out_channels)`."""
  if cfg.encoder == "efficientnet":
    return EfficientNet(cfg.backbone(in_channels), rngs=rngs)
  if cfg.encoder == "cnn":
    return ConvEncoder(in_channels, cfg.cnn_channels, cfg.cnn_strides, pool=cfg.cnn_pool, rngs=rngs)
  if cfg.encoder == "alexnet":
    if not cfg.normalize:   # AlexNet's input scaling is ImageNet's mean/std (conv_encoder.py, AlexNetEncoder)
      raise ValueError("encoder='alexnet' needs normalize=True: its weights expect ImageNet-normalised frames")
    return AlexNetEncoder(in_channels, layers=cfg.alexnet_layers, frozen=cfg.alexnet_frozen,
                          adapter=cfg.alexnet_adapter, adapter_stride=cfg.alexnet_adapter_stride, rngs=rngs)
  raise ValueError(f"encoder must be 'efficientnet', 'cnn' or 'alexnet', not {cfg.encoder!r}")


class ReactiveAgent(nnx.Module):
  """pi(o_{i-P:i}, v_j) -> logits over the 7 actions. `__call__(obs_BxTxHxWx3, goal_BxHxWx3)`, T = P+1."""

  def __init__(self, cfg: ReactiveConfig = ReactiveConfig(), *, rngs: nnx.Rngs):
    if cfg.fusion not in ("early", "late"):
      raise ValueError(f"fusion must be 'early' or 'late', not {cfg.fusion!r}")
    self.cfg = cfg
    self.obs_encoder = build_encoder(cfg, 3, rngs)
    self.goal_encoder = build_encoder(cfg, 6 if cfg.fusion == "early" else 3, rngs)
    feat = self.obs_encoder.out_channels
    self.obs_drop = nnx.Dropout(cfg.encoder_dropout, rngs=rngs)
    self.goal_drop = nnx.Dropout(cfg.encoder_dropout, rngs=rngs)
    self.obs_proj = Dense(feat, cfg.d_model, rngs=rngs)
    self.goal_proj = Dense(feat, cfg.d_model, rngs=rngs)
    self.head = ActionHead(cfg, rngs=rngs)
    if cfg.aux_names:   # only then: a model without them keeps the parameter tree of every earlier run
      self.aux_head = Dense(cfg.mlp_dims[-1], sum(AUX_DIMS[n] for n in cfg.aux_names), rngs=rngs)

  def _prepare(self, images: jax.Array) -> jax.Array:
    # Normalised in float32, then cast once to the compute dtype: every layer follows it (layers.like).
    return prepare_images(images, self.cfg.normalize).astype(compute_dtype(self.cfg.dtype))

  def encode_obs(self, frames: jax.Array) -> jax.Array:
    """(N, H, W, 3) frames -> (N, d) observation embeddings (each frame encoded on its own)."""
    return self.obs_proj(self.obs_drop(self.obs_encoder.features(self._prepare(frames))))

  def encode_goal(self, goal: jax.Array, current: jax.Array | None = None) -> jax.Array:
    """(B, H, W, 3) goal (and, for early fusion, the current frame) -> (B, d) goal embedding."""
    if self.cfg.fusion == "early":
      if current is None:
        raise ValueError("early fusion encodes the goal together with the current frame")
      goal = jnp.concatenate([self._prepare(current), self._prepare(goal)], axis=-1)
    else:
      goal = self._prepare(goal)
    return self.goal_proj(self.goal_drop(self.goal_encoder.features(goal)))

  def decide(self, obs_emb: jax.Array, goal_emb: jax.Array) -> jax.Array:
    """(B, T, d) observation embeddings (oldest first) + (B, d) goal embedding -> (B, num_actions) logits."""
    return self.head(jnp.concatenate([obs_emb, goal_emb[:, None]], axis=1))

  def _tokens(self, obs: jax.Array, goal: jax.Array) -> jax.Array:
    b, t = obs.shape[:2]
    if t != self.cfg.context_size + 1:
      raise ValueError(f"expected {self.cfg.context_size + 1} observation frames, got {t}")
    # All history frames go through the obs encoder as one batch (so BatchNorm sees them together, as in ViNT).
    obs_emb = self.encode_obs(obs.reshape((b * t,) + obs.shape[2:])).reshape(b, t, -1)
    goal_emb = self.encode_goal(goal, obs[:, -1])
    return jnp.concatenate([obs_emb, goal_emb[:, None]], axis=1)

  def __call__(self, obs: jax.Array, goal: jax.Array) -> jax.Array:
    return self.head(self._tokens(obs, goal))

  def with_aux(self, obs: jax.Array, goal: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(logits, {aux name: (B, width) float32}) from one forward: the training loss's view of the model. The
    logits are the same as `__call__`'s; the heads read the classifier's input, as ViNT's distance head."""
    feat = self.head.features(self._tokens(obs, goal))
    logits = self.head.logits(feat).astype(jnp.float32)
    if not self.cfg.aux_names:
      return logits, {}
    out = self.aux_head(feat).astype(jnp.float32)
    widths = [AUX_DIMS[n] for n in self.cfg.aux_names]
    parts = jnp.split(out, np.cumsum(widths)[:-1].tolist(), axis=-1)
    return logits, dict(zip(self.cfg.aux_names, parts))


def count_params(model: nnx.Module) -> int:
  return int(sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))
