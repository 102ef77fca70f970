"""Label-preserving image augmentation for policy examples and world-model windows (numpy + OpenCV).

Every draw comes from the `np.random.Generator` passed in; the pipeline seeds it from (seed, source, epoch,
episode, step), so an example's augmentation is a pure function of the run seed and the example, whatever
the shuffle order, shard or worker count.

What is transformed, and why:
- Observation frames (the P+1 history, or a world model's context + future) all get one draw of every
  parameter: the frames come from one camera moments apart, and jittering them independently would invent
  motion the policy (or world model) would learn to read.
- Photometric jitter (brightness, contrast, saturation, gamma) goes to observations only. The goal is a
  virtual subgoal rendered by the planner; at run time it is always that clean render, never a camera image.
- The small affine (rotation, scale, translation) also goes to observations only by default
  (`affine_goal=False`): it stands in for the real mismatch between the camera and the virtual render
  (registration, calibration, roll), so the policy learns to tolerate it. A few degrees / pixels are far
  below the displacement that decides between bending and advancing, so the expert label stays valid.
  Set `affine_goal=True` to move the goal with the observation (only the appearance then varies).
- Flips mirror observations AND goal and swap the labels, because they change what the action means:
  a horizontal flip turns a bend LEFT into a bend RIGHT (the horizontal bend is about the camera y axis,
  `sim/kinematics.py`), a vertical flip turns UP into DOWN. The intrinsics' principal point sits slightly off
  centre, so a flipped frame is a mirrored world seen through a near-identical camera.
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from broncho_jax.actions import Action
from broncho_jax.configs.inputs import AugmentParams  # noqa: F401  (re-exported)
from broncho_jax.constants import FRAME_HEIGHT, FRAME_WIDTH
from data_pipeline.sources import flip_pose

FRAME_KEYS = ("obs", "context", "future")  # stacks of camera frames (T, H, W, 3)
_HFLIP = np.arange(len(Action))
_HFLIP[[Action.LEFT, Action.RIGHT]] = [Action.RIGHT, Action.LEFT]
_VFLIP = np.arange(len(Action))
_VFLIP[[Action.UP, Action.DOWN]] = [Action.DOWN, Action.UP]
_LUMA = np.asarray([0.299, 0.587, 0.114], np.float32)


def fit_model_size(frames: np.ndarray) -> np.ndarray:
  """Resizes (..., H, W, 3) uint8 frames to the model's 64x85 if they were stored at another size."""
  if frames.shape[-3:-1] == (FRAME_HEIGHT, FRAME_WIDTH):
    return frames
  shrink = frames.shape[-3] > FRAME_HEIGHT or frames.shape[-2] > FRAME_WIDTH
  interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR  # area averaging avoids aliasing when shrinking
  flat = frames.reshape((-1,) + frames.shape[-3:])
  out = np.stack([cv2.resize(f, (FRAME_WIDTH, FRAME_HEIGHT), interpolation=interp) for f in flat])
  return out.reshape(frames.shape[:-3] + out.shape[1:])


def fit_example(example: dict[str, Any]) -> dict[str, Any]:
  """Every image field of an example at model size (a no-op for datasets stored at 64x85)."""
  out = dict(example)
  for key in FRAME_KEYS + ("goal",):
    if key in out:
      out[key] = fit_model_size(out[key])
  return out


def swap_labels(example: dict[str, Any], table: np.ndarray) -> dict[str, Any]:
  """Relabels actions through a permutation table (an involution: LEFT<->RIGHT or UP<->DOWN)."""
  out = dict(example)
  for key in ("action", "actions"):
    if key in out:
      out[key] = table[out[key]].astype(np.asarray(out[key]).dtype)
  if "acceptable" in out:
    # acceptable[a] is whether action a is fine; after the flip action table[a] is, so permute by the inverse.
    out["acceptable"] = np.asarray(out["acceptable"])[np.argsort(table)]
  return out


def flip_example(example: dict[str, Any], horizontal: bool) -> dict[str, Any]:
  """Mirrors every image (observations and goal) and swaps the labels that the mirror changes."""
  axis = -2 if horizontal else -3
  out = swap_labels(example, _HFLIP if horizontal else _VFLIP)
  for key in FRAME_KEYS + ("goal",):
    if key in out:
      out[key] = np.ascontiguousarray(np.flip(out[key], axis=axis))
  if "aux_pose" in out:   # the subgoal's pose in the camera frame mirrors with the frames
    out["aux_pose"] = flip_pose(out["aux_pose"], horizontal)
  return out


def _affine_matrix(rng: np.random.Generator, p: AugmentParams, height: int, width: int) -> np.ndarray:
  angle = rng.uniform(-p.rotate_deg, p.rotate_deg)
  zoom = 1.0 + rng.uniform(-p.scale, p.scale)
  m = cv2.getRotationMatrix2D(((width - 1) / 2.0, (height - 1) / 2.0), angle, zoom)
  m[:, 2] += rng.uniform(-p.translate_px, p.translate_px, size=2)
  return m


def _warp(frames: np.ndarray, m: np.ndarray) -> np.ndarray:
  h, w = frames.shape[-3:-1]
  # Reflected borders: black corners would be a trivial cue that an image was augmented.
  return np.stack([cv2.warpAffine(f, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
                   for f in frames])


def _photometric(frames: np.ndarray, rng: np.random.Generator, p: AugmentParams) -> np.ndarray:
  """One draw of brightness/contrast/saturation/gamma, applied to every frame of the stack.

  Saturation (blend with luma), contrast (about the frame's mean luma) and brightness are together one
  3x4 colour matrix per frame, and gamma a 256-entry table: two OpenCV passes over uint8, ~3x faster than
  the same arithmetic in float numpy.
  """
  b = rng.uniform(-p.brightness, p.brightness)
  c = 1.0 + rng.uniform(-p.contrast, p.contrast)
  s = 1.0 + rng.uniform(-p.saturation, p.saturation)
  g = float(np.exp(rng.uniform(-p.gamma, p.gamma)))
  # x' = c * (luma + s * (x - luma) - mean) + mean + b, with luma = LUMA . x
  mix = c * s * np.eye(3) + c * (1.0 - s) * np.outer(np.ones(3), _LUMA)
  gamma_lut = np.rint(255.0 * (np.arange(256) / 255.0) ** g).astype(np.uint8)
  out = np.empty_like(frames)
  for i, frame in enumerate(frames):
    mean = float(np.dot(cv2.mean(frame)[:3], _LUMA))  # per frame, so contrast keeps each frame's level
    offset = np.full((3, 1), (1.0 - c) * mean + 255.0 * b)
    out[i] = cv2.LUT(cv2.transform(frame, np.hstack([mix, offset]).astype(np.float32)), gamma_lut)
  return out


def augment_example(example: dict[str, Any], rng: np.random.Generator, p: AugmentParams) -> dict[str, Any]:
  """The augmented copy of one example (policy or world-model window); labels keep their meaning.

  The draws happen in a fixed order whatever strengths are zero, so changing one strength does not reshuffle
  the others' randomness.
  """
  out = fit_example(example)
  frame_keys = [k for k in FRAME_KEYS if k in out]
  if not frame_keys:
    raise ValueError(f"example has none of the frame fields {FRAME_KEYS}: {sorted(out)}")
  h, w = out[frame_keys[0]].shape[-3:-1]
  m = _affine_matrix(rng, p, h, w)
  photo_seed = rng.integers(2**63)
  do_h, do_v = rng.random() < p.hflip_p, rng.random() < p.vflip_p

  sizes = [len(out[k]) for k in frame_keys]
  frames = np.concatenate([out[k] for k in frame_keys])  # one stack: identical treatment for all frames
  if p.rotate_deg or p.scale or p.translate_px:
    frames = _warp(frames, m)
    if p.affine_goal and "goal" in out:
      out["goal"] = _warp(out["goal"][None], m)[0]
  if p.brightness or p.contrast or p.saturation or p.gamma:
    frames = _photometric(frames, np.random.default_rng(photo_seed), p)
  for key, part in zip(frame_keys, np.split(frames, np.cumsum(sizes)[:-1])):
    out[key] = part
  if do_h:
    out = flip_example(out, horizontal=True)
  if do_v:
    out = flip_example(out, horizontal=False)
  return out
