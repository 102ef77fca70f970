"""Normalised cross-correlation of small frames: the cheap image similarity for relocalisation.

A live frame is compared with tens of virtual views every control cycle (agents/navigator.py), so the
similarity must cost a dot product: each frame becomes a grey, zero-mean, unit-norm vector once, and the
correlation of two frames is the dot product of their vectors (1 identical up to brightness and contrast,
0 unrelated). Brightness and contrast invariance is the point: the live camera (phantom, ex vivo tissue)
and the virtual renderer differ in colour and exposure, while the airway's shape (the dark lumen openings)
is what both show. Numpy only: the runtime imports it.
"""
from __future__ import annotations

import numpy as np


def ncc_features(frames: np.ndarray, pool: int = 2) -> np.ndarray:
  """(N, D) float32 unit vectors of uint8 (N, H, W, 3) or (H, W, 3) frames, grey and `pool`x`pool` averaged
  (the fine texture differs between the real and the virtual style; the layout of the openings does not)."""
  x = np.asarray(frames, np.float32)
  if x.ndim == 3:
    x = x[None]
  if x.ndim != 4 or x.shape[-1] != 3:
    raise ValueError(f"frames must be (N, H, W, 3) or (H, W, 3), got shape {x.shape}")
  g = x.mean(-1)
  n, h, w = g.shape
  h2, w2 = h // pool * pool, w // pool * pool
  g = g[:, :h2, :w2].reshape(n, h2 // pool, pool, w2 // pool, pool).mean((2, 4)).reshape(n, -1)
  g = g - g.mean(1, keepdims=True)
  norm = np.linalg.norm(g, axis=1, keepdims=True)
  return (g / np.maximum(norm, 1e-6)).astype(np.float32)


def ncc(a: np.ndarray, b: np.ndarray, pool: int = 2) -> np.ndarray:
  """Correlation matrix (N, M) between two frame stacks (or single frames)."""
  return ncc_features(a, pool) @ ncc_features(b, pool).T
