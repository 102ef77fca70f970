"""Action-conditioned video DiT over VAE latents, laid out as IRASim (Latte-style spatial/temporal blocks).

Input: a window of latents z (B, F, h, w, c): h+1 clean context frames followed by K noisy future frames,
a timestep per frame (0 on context frames) and K actions (one per future frame). Output: predicted noise of
every frame (the loss and the samplers use the future frames only).

- Patch embedding: non-overlapping p x p patches of each frame, one Linear to D.
- Blocks alternate spatial (attention among the N patches of one frame: (B*F, N, D)) and temporal (attention
  across the F frames at one patch position: (B*N, F, D)); `depth` counts both kinds. Temporal attention is
  causal by default (a frame sees itself and earlier frames), configurable to full.
- Conditioning per frame: sinusoidal timestep embedding (256-d, [cos, sin], max period 1e4) -> MLP, plus a
  frame-level action embedding (`nnx.Embed` over the 7 actions and a NO_ACTION id for context frames, which
  plays IRASim's learned mask embedding). Future frame k carries the action that led to it (a_{i+k-1}).
- adaLN-Zero (DiT): each block's SiLU -> Linear(D, 6D) modulation has zero weight and bias, and so do the
  final layer's modulation and output Linear, so the network outputs exactly zero at initialisation. The final
  layer is conditioned on actions too (IRASim's ignores them, a known bug of theirs).
- Positional embeddings are constants (2-D sincos over the patch grid, 1-D sincos over frames), not parameters.
- LayerNorm without affine, eps 1e-6; Xavier-uniform Linears; attention via `jax.nn.dot_product_attention`.

`dtype="bfloat16"`: the blocks compute in bfloat16 (float32 parameters; LayerNorm statistics and attention's
softmax in float32), the timestep embedding is built in float32 and cast, the predicted noise returns float32.

`make_model_fn(graphdef, state)` returns the pure function the samplers in `broncho_jax.models.diffusion` call.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.actions import NUM_ACTIONS
from broncho_jax.constants import FRAME_HEIGHT
from broncho_jax.models import layers, warp_prior
from broncho_jax.configs.model_configs import DiTConfig, dit_config  # noqa: F401  (re-exported: configs live apart from flax)

NO_ACTION = NUM_ACTIONS   # the action id of context frames (and of dropped actions in training)
TIMESTEP_DIM = 256


# ---------------------------------------------------------------------------------------- constant embeddings
@functools.lru_cache(maxsize=None)
def _sincos_1d_cached(dim: int, positions: tuple[int, ...]) -> np.ndarray:
  omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
  out = np.asarray(positions, np.float64)[:, None] * omega[None]
  return np.concatenate([np.sin(out), np.cos(out)], axis=1).astype(np.float32)


def sincos_1d(dim: int, positions: np.ndarray) -> np.ndarray:
  """(len(positions), dim) [sin, cos] table with max period 1e4 (MAE/DiT's layout), float32."""
  return _sincos_1d_cached(int(dim), tuple(int(p) for p in np.asarray(positions).reshape(-1)))


def sincos_2d(dim: int, grid_h: int, grid_w: int) -> np.ndarray:
  """(grid_h * grid_w, dim), row-major patches: half the channels encode the row, half the column."""
  rows, cols = np.meshgrid(np.arange(grid_h), np.arange(grid_w), indexing="ij")
  return np.concatenate([sincos_1d(dim // 2, rows), sincos_1d(dim // 2, cols)], axis=1)


def timestep_embedding(t: jax.Array, dim: int = TIMESTEP_DIM, max_period: float = 10000.0) -> jax.Array:
  """DiT's [cos, sin] sinusoidal embedding of (possibly fractional) timesteps, shape t.shape + (dim,)."""
  half = dim // 2
  freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
  args = jnp.asarray(t, jnp.float32)[..., None] * freqs
  return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


# ---------------------------------------------------------------------------------------- layers
class Linear(nnx.Module):
  """Dense layer initialised Xavier-uniform (DiT's default) or all-zero (adaLN-Zero), kernel (in, out)."""

  def __init__(self, din: int, dout: int, *, rngs: nnx.Rngs, zero: bool = False):
    bound = math.sqrt(6.0 / (din + dout))
    self.kernel = nnx.Param(layers.constant((din, dout), 0.0) if zero else layers.init_uniform(rngs, (din, dout), bound))
    self.bias = nnx.Param(layers.constant((dout,), 0.0))

  def __call__(self, x: jax.Array) -> jax.Array:
    return x @ layers.like(self.kernel[...], x) + layers.like(self.bias[...], x)


def layer_norm(x: jax.Array, eps: float = 1e-6) -> jax.Array:
  xf = x.astype(jnp.float32)   # statistics in float32 (a no-op for float32 activations)
  mean = jnp.mean(xf, axis=-1, keepdims=True)
  var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
  return ((xf - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


def modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
  return x * (1.0 + scale) + shift


class Attention(nnx.Module):

  def __init__(self, dim: int, heads: int, *, rngs: nnx.Rngs):
    self.heads = heads
    self.qkv = Linear(dim, 3 * dim, rngs=rngs)
    self.proj = Linear(dim, dim, rngs=rngs)

  def __call__(self, x_SxLxD: jax.Array, causal: bool) -> jax.Array:
    s, length, d = x_SxLxD.shape
    qkv = self.qkv(x_SxLxD).reshape(s, length, 3, self.heads, d // self.heads)
    out = jax.nn.dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], is_causal=causal)
    return self.proj(out.reshape(s, length, d))


class Block(nnx.Module):
  """One adaLN-Zero transformer block; `temporal` picks which axis of (B, F, N, D) it attends over."""

  def __init__(self, cfg: DiTConfig, temporal: bool, *, rngs: nnx.Rngs):
    self.temporal, self.causal = temporal, temporal and cfg.temporal_causal
    hidden = int(cfg.dim * cfg.mlp_ratio)
    self.attn = Attention(cfg.dim, cfg.heads, rngs=rngs)
    self.fc1 = Linear(cfg.dim, hidden, rngs=rngs)
    self.fc2 = Linear(hidden, cfg.dim, rngs=rngs)
    self.ada = Linear(cfg.dim, 6 * cfg.dim, rngs=rngs, zero=True)

  def __call__(self, x_BxFxNxD: jax.Array, c_BxFxD: jax.Array) -> jax.Array:
    b, f, n, d = x_BxFxNxD.shape
    mod = self.ada(jax.nn.silu(c_BxFxD))[:, :, None]                 # per frame, shared by its patches
    shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = jnp.split(mod, 6, axis=-1)
    h = modulate(layer_norm(x_BxFxNxD), shift_a, scale_a)
    if self.temporal:
      h = self.attn(h.transpose(0, 2, 1, 3).reshape(b * n, f, d), self.causal)
      h = h.reshape(b, n, f, d).transpose(0, 2, 1, 3)
    else:
      h = self.attn(h.reshape(b * f, n, d), False).reshape(b, f, n, d)
    x = x_BxFxNxD + gate_a * h
    h = modulate(layer_norm(x), shift_m, scale_m)
    return x + gate_m * self.fc2(jax.nn.gelu(self.fc1(h), approximate=True))


class DiT(nnx.Module):
  """eps_theta(z_t, t, context, actions): (B, F, h, w, c) latents -> (B, F, h, w, c) predicted noise."""

  def __init__(self, config: DiTConfig, *, rngs: nnx.Rngs):
    self.config = cfg = config.validate()
    p, c = cfg.patch, cfg.latent_shape[2]
    self.patch_embed = Linear(p * p * c, cfg.dim, rngs=rngs)
    self.t_mlp1 = Linear(TIMESTEP_DIM, cfg.dim, rngs=rngs)
    self.t_mlp2 = Linear(cfg.dim, cfg.dim, rngs=rngs)
    self.action_embed = nnx.Embed(NUM_ACTIONS + 1, cfg.dim, rngs=rngs,
                                  embedding_init=nnx.initializers.normal(cfg.action_embed_std))
    self.blocks = nnx.List([Block(cfg, temporal=bool(i % 2), rngs=rngs) for i in range(cfg.depth)])
    self.final_ada = Linear(cfg.dim, 2 * cfg.dim, rngs=rngs, zero=True)
    self.final = Linear(cfg.dim, p * p * c, rngs=rngs, zero=True)

  def patchify(self, z_BxFxHxWxC: jax.Array) -> jax.Array:
    b, f, h, w, c = z_BxFxHxWxC.shape
    p = self.config.patch
    x = z_BxFxHxWxC.reshape(b, f, h // p, p, w // p, p, c).transpose(0, 1, 2, 4, 3, 5, 6)
    return x.reshape(b, f, (h // p) * (w // p), p * p * c)

  def unpatchify(self, x_BxFxNxP: jax.Array) -> jax.Array:
    b, f = x_BxFxNxP.shape[:2]
    (gh, gw), p, c = self.config.grid, self.config.patch, self.config.latent_shape[2]
    x = x_BxFxNxP.reshape(b, f, gh, gw, p, p, c).transpose(0, 1, 2, 4, 3, 5, 6)
    return x.reshape(b, f, gh * p, gw * p, c)

  def conditioning(self, t_BxF: jax.Array, frame_actions_BxF: jax.Array) -> jax.Array:
    dtype = layers.compute_dtype(self.config.dtype)
    temb = self.t_mlp2(jax.nn.silu(self.t_mlp1(timestep_embedding(t_BxF).astype(dtype))))
    return temb + self.action_embed(frame_actions_BxF).astype(dtype)

  def __call__(self, z_BxFxHxWxC: jax.Array, t_BxF: jax.Array, frame_actions_BxF: jax.Array) -> jax.Array:
    cfg = self.config
    b, f = z_BxFxHxWxC.shape[:2]
    if tuple(z_BxFxHxWxC.shape[2:]) != tuple(cfg.latent_shape):
      raise ValueError(f"DiT expects latents (B, F, {cfg.latent_shape}), got {z_BxFxHxWxC.shape}")
    if f > cfg.max_frames:
      raise ValueError(f"window of {f} frames exceeds max_frames={cfg.max_frames}")
    if t_BxF.shape != (b, f) or frame_actions_BxF.shape != (b, f):
      raise ValueError(f"timesteps {t_BxF.shape} and frame actions {frame_actions_BxF.shape} must be {(b, f)}")
    x = self.patch_embed(self.patchify(z_BxFxHxWxC.astype(layers.compute_dtype(cfg.dtype))))
    # Constants built with numpy at trace time (not attributes: NNX would carry arrays as model state).
    x = (x + jnp.asarray(sincos_2d(cfg.dim, *cfg.grid)[None, None], x.dtype)
         + jnp.asarray(sincos_1d(cfg.dim, np.arange(f))[None, :, None], x.dtype))
    c = self.conditioning(t_BxF, frame_actions_BxF)
    for block in self.blocks:
      x = block(x, c)
    shift, scale = jnp.split(self.final_ada(jax.nn.silu(c))[:, :, None], 2, axis=-1)
    return self.unpatchify(self.final(modulate(layer_norm(x), shift, scale))).astype(jnp.float32)


def frame_actions(actions_BxK: jax.Array, n_frames: int) -> jax.Array:
  """(B, F) per-frame action ids: NO_ACTION on the F-K context frames, then the K actions."""
  actions_BxK = jnp.asarray(actions_BxK, jnp.int32)
  b, k = actions_BxK.shape
  if not 1 <= k < n_frames + 1:
    raise ValueError(f"{k} actions for a window of {n_frames} frames")
  return jnp.concatenate([jnp.full((b, n_frames - k), NO_ACTION, jnp.int32), actions_BxK], axis=1)


def apply(model: DiT, z_BxF: jax.Array, t_BxF: jax.Array, actions_BxK: jax.Array) -> jax.Array:
  """The model as the samplers' `ModelFn`: actions are the K future frames' actions.

  With `warp_prior` the network's output is read as a correction to the shift-last warp of the last (clean)
  context frame (models/warp_prior.py) and returned as noise, so samplers, the critic and export see an
  ordinary epsilon model. Here, not in `DiT.__call__`: only the caller knows K (dropped actions are NO_ACTION,
  like context frames); a dropped action warps as the identity (copy-last)."""
  out = model(z_BxF, t_BxF, frame_actions(actions_BxK, z_BxF.shape[1]))
  cfg = model.config
  if not cfg.warp_prior:
    return out
  k = actions_BxK.shape[1]
  last = z_BxF[:, -k - 1].astype(jnp.float32)
  prior = warp_prior.warp_latents(last, actions_BxK, FRAME_HEIGHT / cfg.latent_shape[0])
  return warp_prior.eps_from_residual(z_BxF.astype(jnp.float32), t_BxF, out, prior, cfg.warp_schedule)


def make_model_fn(graphdef: nnx.GraphDef, *state):
  """A pure (x, t_frames, actions_BxK) -> eps closure over split model state, for jit/scan/vmap."""
  def model_fn(x, t, actions):
    return apply(nnx.merge(graphdef, *state), x, t, actions)
  return model_fn
