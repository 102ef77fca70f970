"""Frame checks before inference: a frame that cannot be trusted holds the robot, it never moves it.

A policy fed a black, blown-out, NaN, wrongly sized or frozen frame still returns an action with a
confident-looking argmax; the only safe answer to such a frame is no motion. The checks are cheap
(a few reductions on an 85x64 image) and run on every capture:
  missing        the camera returned nothing
  wrong_dtype    not uint8 (float frames are checked for NaN/inf first: "nan")
  wrong_shape    not the model's H x W x 3
  blank          almost no signal (max below `blank_max`) or no structure (std below `blank_std`):
                 lens covered, light off, cable unplugged with a black test pattern
  saturated      more than `saturated_fraction` of the pixels at or above `saturated_level` in every
                 channel: lens against the mucosa, light too strong, a white test pattern
  stale          bit-identical to the previous frame (a frozen driver: real sensors never repeat a frame
                 exactly), the timestamp did not advance or is not finite (NaN, inf), or the frame
                 is older than `max_age_s`
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import time

import numpy as np
from broncho_jax.constants import FRAME_SHAPE

REASONS = ("missing", "wrong_dtype", "nan", "wrong_shape", "blank", "saturated", "stale")


@dataclasses.dataclass(frozen=True)
class FrameCheckConfig:
  image_shape: tuple[int, int, int] = FRAME_SHAPE
  blank_max: float = 12.0           # brightest pixel below this: no light reaches the sensor
  blank_std: float = 1.5            # grey-level standard deviation below this: a flat field, no anatomy
  saturated_level: int = 250
  saturated_fraction: float = 0.6
  stale_repeats: int = 1            # this many consecutive bit-identical repeats make a frame stale
  max_age_s: float | None = 1.0     # capture timestamp (time.monotonic) older than this at check: stale


@dataclasses.dataclass(frozen=True)
class FrameProblem:
  reason: str      # one of REASONS
  detail: str

  def __str__(self) -> str:
    return f"{self.reason}: {self.detail}"


class FrameChecker:
  """Stateful (it remembers the previous frame and timestamp); `check` returns None for a good frame."""

  def __init__(self, cfg: FrameCheckConfig = FrameCheckConfig()):
    self.cfg = cfg
    self._last_digest: bytes | None = None
    self._repeats = 0
    self._last_ts: float | None = None

  def reset(self) -> None:
    self._last_digest, self._repeats, self._last_ts = None, 0, None

  def check(self, frame, timestamp: float | None = None, now: float | None = None) -> FrameProblem | None:
    cfg = self.cfg
    if frame is None:
      return FrameProblem("missing", "the camera returned no frame")
    x = np.asarray(frame)
    if x.dtype != np.uint8:
      if np.issubdtype(x.dtype, np.floating) and not np.isfinite(x).all():
        return FrameProblem("nan", f"{int((~np.isfinite(x)).sum())} non-finite values in a {x.dtype} frame")
      return FrameProblem("wrong_dtype", f"expected uint8, got {x.dtype}")
    if x.shape != tuple(cfg.image_shape):
      return FrameProblem("wrong_shape", f"expected {tuple(cfg.image_shape)}, got {x.shape}")
    stale = self._stale(x, timestamp, now)
    if stale is not None:
      return stale
    if x.max() < cfg.blank_max:
      return FrameProblem("blank", f"max level {int(x.max())} < {cfg.blank_max:g}")
    sat = float((x.min(axis=-1) >= cfg.saturated_level).mean())
    if sat > cfg.saturated_fraction:   # before the flat-field test: a white-out is flat too, but says more
      return FrameProblem("saturated", f"{sat:.0%} of pixels at >= {cfg.saturated_level}")
    grey = x.mean(axis=-1)
    if grey.std() < cfg.blank_std:
      return FrameProblem("blank", f"flat image (std {grey.std():.2f} < {cfg.blank_std:g})")
    return None

  def _stale(self, x: np.ndarray, timestamp: float | None, now: float | None) -> FrameProblem | None:
    cfg = self.cfg
    digest = hashlib.blake2b(x.tobytes(), digest_size=16).digest()
    self._repeats = self._repeats + 1 if digest == self._last_digest else 0
    self._last_digest = digest
    if timestamp is not None and not math.isfinite(timestamp):
      # NaN compares false with everything: it would pass the ordering and age checks below and, kept as the
      # last timestamp, switch the ordering check off for the frames after it. Its age is unknown: stale.
      return FrameProblem("stale", f"timestamp {timestamp} is not a finite number: the frame's age is unknown")
    last = self._last_ts
    if timestamp is not None:
      self._last_ts = timestamp if last is None else max(last, timestamp)
    if self._repeats >= cfg.stale_repeats:
      return FrameProblem("stale", f"bit-identical to the previous {self._repeats} frame(s): frozen camera?")
    if timestamp is None:
      return None
    if last is not None and timestamp <= last:
      return FrameProblem("stale", f"timestamp {timestamp:.3f} did not advance (previous {last:.3f})")
    if cfg.max_age_s is not None:
      age = (time.monotonic() if now is None else now) - timestamp
      if age > cfg.max_age_s:
        return FrameProblem("stale", f"frame is {age:.2f} s old (> {cfg.max_age_s:g} s)")
    return None
