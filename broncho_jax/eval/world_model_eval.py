"""Future-frame prediction quality of a trained world model (VAE + DiT runs), per horizon step.

For n validation windows (1 context frame .. the DiT's h+1, then `horizon` true future frames and the actions
executed between them), the DiT rolls out the future latents with few-step DDIM from the true actions; the
frozen VAE decodes them; PSNR and SSIM (`broncho_jax.metrics.ssim`, scikit-image's) against the true frames are
reported per future step k = 1..horizon, beside three references:
  - copy-last: the last context frame repeated (no motion model at all), the baseline to beat;
  - vae: decode(encode(true frame)), the ceiling the VAE leaves the DiT;
  - shuffled: the same rollout with another window's actions (same noise), which should score worse if the
    model uses its actions (Fig. S17's premise).
Rollouts use one noise key for all windows of a batch, so differences between rows come from their inputs.
"""
from __future__ import annotations

import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.models import diffusion
from broncho_jax.models import dit as dit_lib, vae as vae_lib
from broncho_jax.metrics.ssim import ssim_batch


def _load_dit(dit_workdir: str):
  from broncho_jax.train import restore
  config, task, model = restore.load_run(dit_workdir)
  if config.task != "dit":
    raise ValueError(f"{dit_workdir} is a {config.task!r} run, not a dit run")
  return config, task.schedule, nnx.split(model, nnx.Param, ...)


def _window_batches(data_path: str, context: int, horizon: int, n: int, split: str, val_fraction: float,
                    split_salt: str, seed: int):
  """n windows (or all, if fewer) drawn at random from the split: frames (n, h+1+K, ...) uint8, actions (n, K).

  Step datasets and exploration-triplet datasets both work (`world_model_input.load_frames`)."""
  from data_pipeline.world_model_input import load_frames
  ef = load_frames(data_path, split=split, context=context, horizon=horizon, val_fraction=val_fraction,
                   split_salt=split_salt)
  if len(ef.anchors) == 0:
    raise ValueError(f"{data_path}: split {split!r} has no windows of {context + 1}+{horizon} frames")
  rng = np.random.default_rng(seed)
  anchors = np.sort(rng.choice(ef.anchors, size=min(n, len(ef.anchors)), replace=False))
  frames = np.stack([ef.frames[a - context:a + horizon + 1] for a in anchors])
  return frames, np.stack([ef.executed[a:a + horizon] for a in anchors]).astype(np.int32)


def _metrics(pred_BxKxHxWxC: np.ndarray, true_BxKxHxWxC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Per-window, per-step PSNR and SSIM, each (B, K)."""
  b, k = true_BxKxHxWxC.shape[:2]
  p = jnp.asarray(pred_BxKxHxWxC, jnp.float32).reshape((b * k,) + true_BxKxHxWxC.shape[2:])
  t = jnp.asarray(true_BxKxHxWxC, jnp.float32).reshape(p.shape)
  return (np.asarray(vae_lib.psnr(p, t)).reshape(b, k), np.asarray(ssim_batch(p, t)).reshape(b, k))


def evaluate_world_model(vae_workdir: str, dit_workdir: str, data_path: str, horizon: int, ddim_steps: int,
                         n: int, *, batch_size: int = 16, split: str = "val", seed: int = 0,
                         eta: float = 0.0, clip_x0: float | None = None) -> dict[str, Any]:
  """Per-horizon-step PSNR/SSIM of predicted future frames vs the truth, against copy-last-frame.

  `horizon` may be at most the DiT's trained K (temporal attention is causal by default, so a shorter
  rollout is the trained one's prefix). Returns lists indexed by step k-1 plus their means and the count.
  """
  from broncho_jax.train.tasks.world_model import _vae_fns
  config, schedule, (graphdef, params, rest) = _load_dit(dit_workdir)
  trained_k, h = int(config.input.horizon), int(config.input.context)
  if not 1 <= horizon <= trained_k:
    raise ValueError(f"horizon must be in [1, {trained_k}] (the DiT was trained on {trained_k} future frames)")
  if n < 1:
    raise ValueError(f"n must be >= 1, got {n}")
  encode, decode = _vae_fns(vae_workdir)
  model_fn = dit_lib.make_model_fn(graphdef, params, rest)

  @jax.jit
  def rollout(z_context, actions, key):
    window = diffusion.ddim_sample(model_fn, z_context, actions, key, schedule, n_future=horizon,
                                   steps=ddim_steps, eta=eta, clip_x0=clip_x0)
    return window[:, h + 1:]

  frames, actions = _window_batches(data_path, h, horizon, n, split, float(config.input.val_fraction),
                                    str(config.input.split_salt), seed)
  true = frames[:, h + 1:].astype(np.float32) / 255.0
  rows: dict[str, list] = {k: [] for k in ("psnr_model", "ssim_model", "psnr_shuffled", "ssim_shuffled",
                                           "psnr_copy_last", "ssim_copy_last", "psnr_vae", "ssim_vae")}
  key = jax.random.key(seed)
  rng = np.random.default_rng([seed, 1])
  for s in range(0, len(frames), batch_size):
    fb, ab, tb = frames[s:s + batch_size], actions[s:s + batch_size], true[s:s + batch_size]
    b = len(fb)
    pad = batch_size - b   # fixed shapes: one compile for every batch
    fpad = np.concatenate([fb, np.repeat(fb[-1:], pad, axis=0)]) if pad else fb
    apad = np.concatenate([ab, np.repeat(ab[-1:], pad, axis=0)]) if pad else ab
    flat = fpad.reshape((-1,) + fpad.shape[2:])
    z = np.asarray(encode(flat))
    z = z.reshape(fpad.shape[:2] + z.shape[1:])
    z_ctx = jnp.asarray(z[:, :h + 1])
    ashuf = apad.copy()
    cycle = rng.permutation(b)
    ashuf[cycle] = apad[np.roll(cycle, 1)]   # a random cycle: every window takes another window's actions
    for name, acts in (("model", apad), ("shuffled", ashuf)):
      zf = rollout(z_ctx, jnp.asarray(acts[:, :horizon]), key)
      img = np.asarray(decode(zf.reshape((-1,) + zf.shape[2:]))).reshape((batch_size, horizon) + tb.shape[2:])
      p, q = _metrics(img[:b], tb)
      rows[f"psnr_{name}"].append(p)
      rows[f"ssim_{name}"].append(q)
    recon = np.asarray(decode(jnp.asarray(z[:, h + 1:].reshape((-1,) + z.shape[2:])))).reshape(
        (batch_size, horizon) + tb.shape[2:])
    p, q = _metrics(recon[:b], tb)
    rows["psnr_vae"].append(p)
    rows["ssim_vae"].append(q)
    last = np.repeat(fb[:, h:h + 1].astype(np.float32) / 255.0, horizon, axis=1)
    p, q = _metrics(last, tb)
    rows["psnr_copy_last"].append(p)
    rows["ssim_copy_last"].append(q)
  out: dict[str, Any] = {"n": int(len(frames)), "horizon": horizon, "ddim_steps": ddim_steps,
                         "context_frames": h + 1, "clip_x0": clip_x0}
  for k, v in rows.items():
    per_step = np.concatenate(v).mean(axis=0)
    out[k] = [float(x) for x in per_step]
    out[f"{k}_mean"] = float(per_step.mean())
  return out


def format_report(result: dict[str, Any]) -> str:
  """A small text table (k, model/copy-last/vae/shuffled PSNR and SSIM) plus the JSON."""
  lines = ["k  psnr_model psnr_copy psnr_vae psnr_shuf | ssim_model ssim_copy ssim_vae ssim_shuf"]
  for k in range(result["horizon"]):
    lines.append(f"{k + 1:<2} {result['psnr_model'][k]:10.2f} {result['psnr_copy_last'][k]:9.2f} "
                 f"{result['psnr_vae'][k]:8.2f} {result['psnr_shuffled'][k]:9.2f} | "
                 f"{result['ssim_model'][k]:10.4f} {result['ssim_copy_last'][k]:9.4f} "
                 f"{result['ssim_vae'][k]:8.4f} {result['ssim_shuffled'][k]:9.4f}")
  return "\n".join(lines) + "\n" + json.dumps(result)
