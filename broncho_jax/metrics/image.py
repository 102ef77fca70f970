"""Image-similarity scores of frame sets: SSIM (skimage's gaussian-weighted SSIM, metrics.ssim) and LPIPS
(AlexNet/VGG, metrics.lpips), batched and jitted; `quality_metrics` compares translated and raw frames
against a reference set (CycleGAN's translation quality: the trainer's eval and `broncho style-eval`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.metrics.lpips import lpips_distance
from broncho_jax.metrics.ssim import ssim_batch


@jax.jit
def _ssim_pairs(a_uint8, b_uint8):
  return ssim_batch(a_uint8.astype(jnp.float32) / 255.0, b_uint8.astype(jnp.float32) / 255.0)


def ssim_scores(a_uint8: np.ndarray, b_uint8: np.ndarray, batch_size: int = 64) -> np.ndarray:
  return np.concatenate([np.asarray(_ssim_pairs(a_uint8[i:i + batch_size], b_uint8[i:i + batch_size]))
                         for i in range(0, len(a_uint8), batch_size)])


def lpips_scores(a_uint8: np.ndarray, b_uint8: np.ndarray, params, batch_size: int = 64) -> np.ndarray:
  fn = jax.jit(lpips_distance)
  return np.concatenate([np.asarray(fn(params, a_uint8[i:i + batch_size] / 255.0, b_uint8[i:i + batch_size] / 255.0))
                         for i in range(0, len(a_uint8), batch_size)])


def quality_metrics(real: np.ndarray, translated: np.ndarray, true_virtual: np.ndarray,
                    lpips_params=None) -> dict[str, float]:
  """Mean / std SSIM (higher = closer) and, with LPIPS weights, LPIPS (lower = closer) of translated and raw
  real frames against the true virtual views; `*_gain` is translated minus raw (SSIM) or raw minus translated
  (LPIPS), positive when translation helps; `*_win_rate` the share of frames where it does."""
  if not real.shape == translated.shape == true_virtual.shape:
    raise ValueError(f"shapes differ: real {real.shape}, translated {translated.shape}, virtual {true_virtual.shape}")
  s_tr, s_raw = ssim_scores(translated, true_virtual), ssim_scores(real, true_virtual)
  out = {"n": int(len(real)), "ssim_translated": float(s_tr.mean()), "ssim_raw": float(s_raw.mean()),
         "ssim_translated_std": float(s_tr.std()), "ssim_raw_std": float(s_raw.std()),
         "ssim_gain": float((s_tr - s_raw).mean()), "ssim_win_rate": float(np.mean(s_tr > s_raw))}
  if lpips_params is not None:
    l_tr, l_raw = lpips_scores(translated, true_virtual, lpips_params), lpips_scores(real, true_virtual, lpips_params)
    out.update({"lpips_translated": float(l_tr.mean()), "lpips_raw": float(l_raw.mean()),
                "lpips_translated_std": float(l_tr.std()), "lpips_raw_std": float(l_raw.std()),
                "lpips_gain": float((l_raw - l_tr).mean()), "lpips_win_rate": float(np.mean(l_tr < l_raw))})
  return out
