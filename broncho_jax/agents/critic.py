"""The world-model critic: which candidate action sequence brings the scope's view closest to the target view.

The paper (World model Implementation): when the strategic agent's plan conflicts with the reactive agent, each
candidate action sequence is rolled out by the action-conditioned latent DiT from the current frames, and the
candidate whose predicted final frame is perceptually closest (LPIPS) to the target's virtual view wins.

`rank_candidates` is that decision as ONE jitted pure function, frames in, scores out:
  encode the context frames (VAE posterior mean) -> `diffusion.sample_candidates` (few-step DDIM, one noise key
  shared by every candidate, so the ranking reflects the actions and not the draws) -> decode only the LAST
  predicted frame of each candidate (the only frame scored: decoding all K would double the VAE's share of the
  cost) -> LPIPS to the target view -> argmin (lower = closer; consensus.py executes `candidates[best, 0]`).

This module is the decision only (docs/architecture.md, rank 3: it imports models and metrics, never train
or export). Building a critic from models or trained runs, and writing it into a bundle, is
broncho_jax/export/critic.py. The flax-free runtime never imports this module -- it runs the exported
`critic_decision` of a bundle -- and `agents/__init__.py` does not import it (tests/agents/test_import_hygiene.py).

The noise: a fixed key per critic (`critic_key(seed)`), the same at every decision, so a decision is a pure
function of (frames, candidates, target) and the exported critic reproduces the training-side one exactly.
"""
from __future__ import annotations

import dataclasses
import functools
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.actions import NUM_ACTIONS
from broncho_jax.formats.bundle import CRITIC_ARGS, CRITIC_OUTPUTS  # noqa: F401  (the bundle's names)
from broncho_jax.metrics import lpips as lpips_lib
from broncho_jax.models import diffusion, dit as dit_lib

CRITIC_FUNCTION = "critic_decision"
NOISE_KEY = "noise_key"          # the critic's fixed key travels with its weights (raw uint32 key data)
SCHEDULE_FIELDS = ("betas", "alphas", "alphas_cumprod", "alphas_cumprod_prev", "posterior_variance")
# The experiments' horizons (experiments/world_model.py): the DiT window is 1 context + K future frames.
VARIANT_HORIZON = {"paper": 15, "small": 5, "tiny": 2}


@functools.partial(jax.tree_util.register_dataclass, data_fields=["vae", "dit", "lpips", "schedule"],
                   meta_fields=["vae_graphdef", "dit_graphdef", "context_frames", "max_steps", "image_shape"])
@dataclasses.dataclass(frozen=True)
class CriticParams:
  """Everything a decision needs. Arrays are leaves; the graph definitions and sizes are static."""
  vae_graphdef: Any                  # nnx.GraphDef of the frozen VAE
  dit_graphdef: Any                  # nnx.GraphDef of the DiT
  context_frames: int                # h+1 frames the DiT conditions on
  max_steps: int                     # K the DiT was trained to roll out (max_frames - context_frames)
  image_shape: tuple[int, int, int]  # (H, W, 3) of frames and target views
  vae: Any                           # nnx.State: encoder, decoder, running latent statistics
  dit: Any                           # nnx.State
  lpips: lpips_lib.LPIPSParams
  schedule: dict[str, jax.Array]     # diffusion.Schedule's arrays, by field name


def critic_key(seed: int = 0) -> jax.Array:
  """The critic's noise key: the seed folded with a stable name (docs/architecture.md's rule for every draw)."""
  return jax.random.fold_in(jax.random.key(int(seed)), zlib.crc32(b"critic") & 0x7FFFFFFF)


def context_window(history_frames: jax.Array, n: int) -> jax.Array:
  """The last `n` frames, oldest first; a shorter history is padded in front with its oldest frame (as the
  runtime pads at episode start). A gather, not a slice, so a symbolic history length exports."""
  idx = jnp.maximum(jnp.arange(n) + (history_frames.shape[0] - n), 0)
  return jnp.take(history_frames, idx, axis=0)


def _unit(frames_u8: jax.Array, what: str, shape: tuple[int, ...]) -> jax.Array:
  if frames_u8.dtype != jnp.uint8 or tuple(frames_u8.shape[-3:]) != tuple(shape):
    raise ValueError(f"{what} must be uint8 (..., {', '.join(map(str, shape))}), got {frames_u8.dtype}"
                     f"{tuple(frames_u8.shape)}")
  return frames_u8.astype(jnp.float32) / 255.0


@functools.partial(jax.jit, static_argnames=("ddim_steps", "clip_x0", "sampler"))
def rank_candidates(params: CriticParams, history_frames: jax.Array, candidates: jax.Array, target_view: jax.Array,
                    key: jax.Array, *, ddim_steps: int = 4, clip_x0: float | None = None, sampler: str = "ddim"
                    ) -> tuple[jax.Array, jax.Array]:
  """(LPIPS scores (K,) float32, best index () int32) of K candidate action sequences (K, S) int32.

  history_frames (n, H, W, 3) uint8, oldest first (the last `context_frames` are used); target_view (H, W, 3)
  uint8; S <= params.max_steps. Lower score = predicted final frame closer to the target.
  `sampler` "ddim" (deterministic, `ddim_steps` steps: the deployed default) or "ddpm" (the paper's ancestral
  chain over all T steps, with the same key: the reference the DDIM shortcut is measured against,
  eval/critic_quality.py); `ddim_steps` and `clip_x0` only apply to DDIM.
  """
  if sampler not in ("ddim", "ddpm"):
    raise ValueError(f"unknown sampler {sampler!r}; use 'ddim' or 'ddpm'")
  if history_frames.ndim != 4:
    raise ValueError(f"history_frames must be (n, H, W, 3), got shape {history_frames.shape}")
  if candidates.ndim != 2 or not 1 <= candidates.shape[1] <= params.max_steps:
    raise ValueError(f"candidates must be (K, S) with 1 <= S <= {params.max_steps} (the DiT's trained horizon), "
                     f"got shape {candidates.shape}")
  context = _unit(context_window(history_frames, params.context_frames), "history_frames", params.image_shape)
  target = _unit(target_view, "target_view", params.image_shape)
  vae = nnx.merge(params.vae_graphdef, params.vae)
  z_context = vae.encode(context)                                          # (h+1, h', w', c)
  model_fn = dit_lib.make_model_fn(params.dit_graphdef, params.dit)
  kwargs = {"steps": ddim_steps, "clip_x0": clip_x0} if sampler == "ddim" else {}
  windows = diffusion.sample_candidates(model_fn, z_context, candidates.astype(jnp.int32), key,
                                        diffusion.Schedule(**params.schedule), sampler=sampler,
                                        **kwargs)  # (K, h+1+S, h', w', c)
  final_KxHxWx3 = vae.decode(windows[:, -1])
  scores = lpips_lib.lpips_distance(params.lpips, final_KxHxWx3, jnp.broadcast_to(target, final_KxHxWx3.shape))
  return scores, jnp.argmin(scores).astype(jnp.int32)


# ------------------------------------------------------------------------------------------ the callable
class Critic:
  """The consensus' critic: `critic(history_frames, candidates, target_view) -> (scores (K,), best)`."""

  def __init__(self, params: CriticParams, *, ddim_steps: int = 4, seed: int = 0, clip_x0: float | None = None,
               source: dict | None = None, sampler: str = "ddim"):
    if ddim_steps < 1:
      raise ValueError(f"ddim_steps must be >= 1, got {ddim_steps}")
    if sampler not in ("ddim", "ddpm"):
      raise ValueError(f"unknown sampler {sampler!r}; use 'ddim' or 'ddpm'")
    self.params, self.ddim_steps, self.seed, self.clip_x0 = params, int(ddim_steps), int(seed), clip_x0
    self.sampler = sampler
    self.key = critic_key(seed)
    self.source = dict(source or {})

  @property
  def context_frames(self) -> int:
    return self.params.context_frames

  @property
  def steps(self) -> int:
    return self.params.max_steps

  def check(self, history_frames, candidates, target_view) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Host-side validation with errors that name the argument (the jitted function sees shapes only)."""
    shape = tuple(self.params.image_shape)
    hist = np.asarray(history_frames)
    if hist.ndim == 3:
      hist = hist[None]
    if hist.dtype != np.uint8 or hist.ndim != 4 or hist.shape[1:] != shape or len(hist) == 0:
      raise ValueError(f"history_frames must be uint8 (n >= 1, {', '.join(map(str, shape))}), got "
                       f"{hist.dtype}{hist.shape}")
    target = np.asarray(target_view)
    if target.dtype != np.uint8 or target.shape != shape:
      raise ValueError(f"target_view must be uint8 {shape}, got {target.dtype}{target.shape}")
    cands = np.asarray(candidates)
    if cands.ndim != 2 or cands.shape[0] < 1 or not 1 <= cands.shape[1] <= self.steps:
      raise ValueError(f"candidates must be (K >= 1, S <= {self.steps}) action ids, got shape {cands.shape}")
    if not np.issubdtype(cands.dtype, np.integer) or cands.min() < 0 or cands.max() >= NUM_ACTIONS:
      raise ValueError(f"candidates must be integer actions in 0..{NUM_ACTIONS - 1}, got {cands.tolist()}")
    return hist, cands.astype(np.int32), target

  def __call__(self, history_frames, candidates, target_view) -> tuple[np.ndarray, int]:
    hist, cands, target = self.check(history_frames, candidates, target_view)
    scores, best = rank_candidates(self.params, hist, cands, target, self.key, ddim_steps=self.ddim_steps,
                                   clip_x0=self.clip_x0, sampler=self.sampler)
    return np.asarray(scores), int(best)
