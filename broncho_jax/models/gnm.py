"""The GNM baseline (Shah et al. 2023) in the reactive agent's framework: same inputs, same 7-way action logits.

GNM has no transformer. Frames are stacked along channels (oldest first, current last) and encoded by
MobileNetV2 twice:
  observations o_{i-P..i} (3(P+1) ch) -> MobileNetV2 -> pool -> Linear(1280, 1024) + ReLU
  [observations, goal]    (3(P+2) ch) -> MobileNetV2 -> pool -> Linear(1280, 1024) + ReLU -> Linear(1024, 1024) + ReLU
  concat -> Linear(2048, 256) + ReLU -> Linear(256, 32) + ReLU -> Linear(32, 7) logits
GNM's own release uses P=5 (6 frames); the default here is the paper's P=1 so that every baseline sees the same
history. Its distance and waypoint heads are replaced by the classifier, as for ViNT.

The ViNT baseline is the reactive agent alone (`reactive.ReactiveAgent`, variant `paper`, early fusion): `build_policy`
names all three so that trainers and the evaluation harness pick a model by name.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from broncho_jax.models.layers import Dense, compute_dtype
from broncho_jax.models.mobilenet import MobileNetV2
from broncho_jax.models.reactive import ReactiveAgent, prepare_images, reactive_config
from broncho_jax.configs.model_configs import GNM_VARIANTS, GNMConfig, gnm_config  # noqa: F401  (re-exported: configs live apart from flax)


class GNM(nnx.Module):
  """`__call__(obs_BxTxHxWx3, goal_BxHxWx3) -> (B, num_actions)` logits, T = P+1 (the ReactiveAgent's signature)."""

  def __init__(self, cfg: GNMConfig = GNMConfig(), *, rngs: nnx.Rngs):
    self.cfg = cfg
    t = cfg.context_size + 1
    self.obs_encoder = MobileNetV2(cfg.encoder(t), rngs=rngs)
    self.goal_encoder = MobileNetV2(cfg.encoder(t + 1), rngs=rngs)
    feat = self.obs_encoder.out_channels
    self.obs_proj = Dense(feat, cfg.obs_encoding, rngs=rngs)
    self.goal_proj1 = Dense(feat, cfg.goal_hidden, rngs=rngs)
    self.goal_proj2 = Dense(cfg.goal_hidden, cfg.goal_encoding, rngs=rngs)
    dims = (cfg.obs_encoding + cfg.goal_encoding,) + tuple(cfg.hidden)
    self.mlp = nnx.List([Dense(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])])
    self.logits = Dense(dims[-1], cfg.num_actions, rngs=rngs)

  def __call__(self, obs: jax.Array, goal: jax.Array) -> jax.Array:
    b, t, h, w, c = obs.shape
    if t != self.cfg.context_size + 1:
      raise ValueError(f"expected {self.cfg.context_size + 1} observation frames, got {t}")
    # (B, T, H, W, 3) -> (B, H, W, 3T): frame-major channels, like torch.cat(frames, dim=1) in NCHW.
    dtype = compute_dtype(self.cfg.dtype)   # layers follow the activations' dtype (layers.like)
    stack = jnp.moveaxis(prepare_images(obs, self.cfg.normalize).astype(dtype), 1, 3).reshape(b, h, w, t * c)
    obs_enc = jax.nn.relu(self.obs_proj(self.obs_encoder.features(stack)))
    both = jnp.concatenate([stack, prepare_images(goal, self.cfg.normalize).astype(dtype)], axis=-1)
    goal_enc = jax.nn.relu(self.goal_proj1(self.goal_encoder.features(both)))
    goal_enc = jax.nn.relu(self.goal_proj2(goal_enc))
    z = jnp.concatenate([obs_enc, goal_enc], axis=-1)
    for linear in self.mlp:
      z = jax.nn.relu(linear(z))
    return self.logits(z).astype(jnp.float32)


POLICIES = ("reactive", "vint", "gnm")


def build_policy(name: str, variant: str = "paper", *, seed: int = 0, **overrides: Any) -> nnx.Module:
  """The reactive agent (our method, late or early fusion by override), ViNT (the same network alone: early
  fusion, full attention, as its public code) or GNM, built with random weights from `seed`."""
  rngs = nnx.Rngs(params=seed, dropout=seed + 1)
  if name == "reactive":
    return ReactiveAgent(reactive_config(variant, **overrides), rngs=rngs)
  if name == "vint":
    return ReactiveAgent(reactive_config(variant, **{"fusion": "early", "mask": "full", **overrides}), rngs=rngs)
  if name == "gnm":
    return GNM(gnm_config(variant, **overrides), rngs=rngs)
  raise ValueError(f"unknown policy {name!r}; known: {POLICIES}")
