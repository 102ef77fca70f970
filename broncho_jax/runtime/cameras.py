"""Cameras: every source returns (RGB uint8 frame at the model size, capture timestamp) from `read()`.

The model sees 85x64 (4:3) frames; the bronchoscope's sensor is 392x392. A camera frame is therefore
centre-cropped to 4:3 and resized with INTER_AREA: the same geometry the simulator's scaled camera
renders (sim/camera.py), so real and simulated frames frame the anatomy alike. Timestamps are
`time.monotonic()` at capture, which the frame checks use to catch frozen sources.

- `SimCamera`: the simulated scope's current view (it shares a `SimWorld` with `robots.SimRobot`).
- `DeviceCamera`: a capture device through OpenCV (`cv2.VideoCapture(index)`). OpenCV queues a few frames
  inside the driver; after a 3 s dwell the head of that queue predates the motion, so each read first
  discards `flush` queued frames and returns a frame captured now.
- `VideoCamera`: a video file (replays a recording; ends with `None` frames, which the loop holds on).
"""
from __future__ import annotations

import time
from typing import Protocol

import cv2
import numpy as np
from broncho_jax.constants import FRAME_HW

MODEL_HW = FRAME_HW


class Camera(Protocol):
  def read(self) -> tuple[np.ndarray | None, float]: ...

  def close(self) -> None: ...


def crop_resize(image: np.ndarray, hw: tuple[int, int] = MODEL_HW) -> np.ndarray:
  """Centre crop to the aspect of `hw`, then INTER_AREA resize; non-HxWx3 input is returned unchanged."""
  img = np.asarray(image)
  if img.ndim != 3 or img.shape[-1] != 3 or img.shape[:2] == tuple(hw):
    return img
  h, w = img.shape[:2]
  target = hw[1] / hw[0]
  if w / h > target:
    cw = int(round(h * target))
    img = img[:, (w - cw) // 2:(w - cw) // 2 + cw]
  else:
    ch = int(round(w / target))
    img = img[(h - ch) // 2:(h - ch) // 2 + ch]
  return cv2.resize(np.ascontiguousarray(img), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


class SimCamera:
  """The simulated scope's view. A capture right after a motion is the frame the simulator rendered for
  the new pose; a repeated capture without motion renders the same pose again with fresh sensor noise,
  as a real sensor delivers a new (not bit-identical) frame every 33 ms."""

  def __init__(self, world):
    self.world = world

  def read(self) -> tuple[np.ndarray | None, float]:
    return self.world.capture(), time.monotonic()

  def close(self) -> None:
    pass


class DeviceCamera:
  def __init__(self, index: int | str = 0, hw: tuple[int, int] = MODEL_HW, flush: int = 4):
    self.cap = cv2.VideoCapture(index)
    if not self.cap.isOpened():
      raise RuntimeError(f"camera {index!r}: cannot open the capture device")
    self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    self.hw, self.flush = hw, int(flush)

  def read(self) -> tuple[np.ndarray | None, float]:
    return _read_capture(self.cap, self.flush, self.hw)

  def close(self) -> None:
    self.cap.release()


def _read_capture(cap, skip: int, hw: tuple[int, int]) -> tuple[np.ndarray | None, float]:
  """Drops `skip` frames (stale buffered ones, or a video's frame step), then one RGB frame at the model size and
  its timestamp; (None, ts) when the capture yields nothing (the frame checks hold the robot)."""
  for _ in range(skip):
    cap.grab()
  ok, bgr = cap.read()
  ts = time.monotonic()
  if not ok or bgr is None:
    return None, ts
  return crop_resize(bgr[..., ::-1], hw), ts


class VideoCamera:
  def __init__(self, path: str, hw: tuple[int, int] = MODEL_HW, frame_step: int = 1):
    self.cap = cv2.VideoCapture(path)
    if not self.cap.isOpened():
      raise RuntimeError(f"{path}: cannot open the video file")
    self.path, self.hw, self.frame_step = path, hw, max(int(frame_step), 1)

  def read(self) -> tuple[np.ndarray | None, float]:
    return _read_capture(self.cap, self.frame_step - 1, self.hw)

  def close(self) -> None:
    self.cap.release()
