"""The PyTorch eager baseline of `broncho bench policy`: the same reactive network in torch, timed beside ours.

The issue's training goal is a ratio (1.5x a PyTorch eager implementation of the same network on the same CPU,
same batch), and this VM's speed swings ~1.6x from minute to minute, so an absolute figure measured once says
little. Here the torch network (`torch_reference.ViNT`, the public ViNT layout, built from our config) runs in the
same process as our step, the two taking turns (`timing.interleaved_times`), and the ratio is what is reported.

torch is not a dependency: `available()` is False without it and the bench leaves the torch keys out.
Both of torch's memory formats are timed, NCHW (what ViNT's code runs) and channels_last (oneDNN's preferred
layout on CPU, faster here); the speedups are against the faster of the two, so they are not flattered.
"""
from __future__ import annotations

import importlib.util
import os
from typing import Any

import numpy as np

from broncho_jax.models.reactive import ReactiveConfig
from broncho_jax.constants import FRAME_HW

FORMATS = ("nchw", "channels_last")


def available() -> bool:
  return importlib.util.find_spec("torch") is not None


def _torch():
  import torch
  torch.set_num_threads(len(os.sched_getaffinity(0)))   # as many threads as XLA's pool has cores
  return torch


def build_torch_vint(cfg: ReactiveConfig, hw: tuple[int, int] = FRAME_HW, seed: int = 0):
  """ViNT in torch with our config's sizes (fusion, context, widths, transformer and MLP dims), padded SAME for
  (h, w) = `hw` as ours is (ViNT's static 224x224 pads would make the last maps 2x2 instead of 2x3 at 64x85)."""
  if cfg.mask != "full":
    raise ValueError("the torch reference runs ViNT's full attention mask only")
  torch = _torch()
  from broncho_jax.bench import torch_reference
  torch.manual_seed(seed)
  return torch_reference.ViNT(context=cfg.context_size, width=cfg.width, depth=cfg.depth, d=cfg.d_model,
                              heads=cfg.num_heads, layers=cfg.num_layers, ff=cfg.ff_dim, mlp=cfg.mlp_dims,
                              late=cfg.fusion == "late", actions=cfg.num_actions,
                              image_size=cfg.padding_size or hw)


def _to_format(torch, x, fmt: str):
  """A 4-D tensor or a module in the memory format `fmt`."""
  return x.to(memory_format=torch.channels_last) if fmt == "channels_last" else x


class TorchTrainStep:
  """One eager training step per call: forward in training mode, cross-entropy, backward, AdamW as ViNT
  (lr 5e-4, weight decay 0.01; the same optimiser as `bench_policy.bench_train`), on a fixed random batch."""

  def __init__(self, cfg: ReactiveConfig, batch: int, hw: tuple[int, int] = FRAME_HW, fmt: str = "nchw",
               seed: int = 0):
    torch = self.torch = _torch()
    self.net = _to_format(torch, build_torch_vint(cfg, hw, seed), fmt).train()
    self.opt = torch.optim.AdamW(self.net.parameters(), lr=5e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01)
    gen = torch.Generator().manual_seed(seed)
    self.obs = _to_format(torch, torch.rand(batch, 3 * (cfg.context_size + 1), *hw, generator=gen), fmt)
    self.goal = _to_format(torch, torch.rand(batch, 3, *hw, generator=gen), fmt)
    self.action = torch.randint(0, cfg.num_actions, (batch,), generator=gen)

  def __call__(self) -> float:
    self.opt.zero_grad(set_to_none=True)
    loss = self.torch.nn.functional.cross_entropy(self.net(self.obs, self.goal), self.action)
    loss.backward()
    self.opt.step()
    return float(loss.detach())   # eager torch on CPU has finished the step when it returns


class TorchStreamStep:
  """The streaming control step in torch, as `policy_step.stream_step` runs it: one backbone pass on the new
  frame (two for early fusion: the goal encoder sees [frame, goal]), the previous frame's embedding and (late
  fusion) the goal's cached, then the transformer and head; inference mode, batch 1."""

  def __init__(self, cfg: ReactiveConfig, hw: tuple[int, int] = FRAME_HW, fmt: str = "nchw", seed: int = 0,
               frames: int = 8):
    if cfg.context_size != 1:
      raise ValueError("the torch streaming step caches one previous frame (context_size 1)")
    torch = self.torch = _torch()
    self.net = _to_format(torch, build_torch_vint(cfg, hw, seed), fmt).eval()
    self.fmt, self.late = fmt, cfg.fusion == "late"
    gen = torch.Generator().manual_seed(seed)
    self.frames = [_to_format(torch, torch.rand(1, 3, *hw, generator=gen), fmt) for _ in range(frames)]
    self.goal, self.calls = self.frames[0], 0
    with torch.inference_mode():
      self.prev = self._embed_obs(self.frames[0])
      self.goal_emb = self._embed_goal(self.frames[0]) if self.late else None

  def _embed_obs(self, frame):
    return self.net.compress_obs_enc(self.net.obs_encoder.pooled(frame))

  def _embed_goal(self, frame):
    x = self.goal if self.late else _to_format(self.torch, self.torch.cat([frame, self.goal], 1), self.fmt)
    return self.net.compress_goal_enc(self.net.goal_encoder.pooled(x))

  def __call__(self) -> np.ndarray:
    frame = self.frames[self.calls % len(self.frames)]
    self.calls += 1
    with self.torch.inference_mode():
      obs = self._embed_obs(frame)
      goal = self.goal_emb if self.late else self._embed_goal(frame)
      tokens = self.torch.stack([self.prev, obs, goal], 1)
      logits = self.net.action_predictor(self.net.decoder(tokens))
      self.prev = obs
      return logits.numpy()


def train_cases(cfg: ReactiveConfig, batch: int, seed: int = 0) -> dict[str, Any]:
  return {f"torch_{fmt}": TorchTrainStep(cfg, batch, fmt=fmt, seed=seed) for fmt in FORMATS}


def stream_cases(late: ReactiveConfig, early: ReactiveConfig, seed: int = 0) -> dict[str, Any]:
  return {f"torch_{name}_{fmt}": TorchStreamStep(cfg, fmt=fmt, seed=seed)
          for name, cfg in (("late", late), ("early", early)) for fmt in FORMATS}


def report(jax_train: float | None, torch_train: dict[str, float], jax_step_p50: dict[str, float],
           torch_step_p50: dict[str, float]) -> dict[str, Any]:
  """The bench's torch keys from the interleaved figures: samples/s per format, step p50 per fusion (the faster
  format) and our speedups against the faster format."""
  import torch
  out: dict[str, Any] = {"torch_version": torch.__version__}
  if jax_train is not None:
    for fmt in FORMATS:
      out[f"torch_eager_train_samples_per_s_{fmt}"] = round(torch_train[f"torch_{fmt}"], 2)
    out["train_speedup_vs_torch_eager"] = round(jax_train / max(torch_train.values()), 3)
  for fusion in ("late", "early"):
    best = min(torch_step_p50[f"torch_{fusion}_{fmt}"] for fmt in FORMATS)
    out[f"torch_eager_step_ms_p50_{fusion}"] = round(best, 3)
    out[f"step_speedup_vs_torch_eager_{fusion}"] = round(best / jax_step_p50[fusion], 3)
  return out
