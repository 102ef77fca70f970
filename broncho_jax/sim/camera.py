"""Pinhole camera of the bronchoscope (docs/architecture.md, "Shared facts") and its scaling to any render size.

The sensor is 392x392. Model inputs are 85x64 (4:3), so a render first takes the centred crop of the
sensor with the target aspect (as the data pipeline's 4:3 centre crop does to a real frame) and then
scales the intrinsics. Camera frame: x right, y down, z forward (OpenCV).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from broncho_jax.constants import CX, CY, FX, FY, SENSOR_HEIGHT, SENSOR_WIDTH
from broncho_jax.constants import FRAME_HEIGHT, FRAME_WIDTH


@dataclasses.dataclass(frozen=True)
class Camera:
  width: int
  height: int
  fx: float
  fy: float
  cx: float
  cy: float

  def ray_directions(self) -> np.ndarray:
    """Unit ray directions in the camera frame, float32 array (H, W, 3), through pixel centres."""
    u = (np.arange(self.width, dtype=np.float64) + 0.5 - self.cx) / self.fx
    v = (np.arange(self.height, dtype=np.float64) + 0.5 - self.cy) / self.fy
    uu, vv = np.meshgrid(u, v)
    d = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)

  def project(self, points_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) of camera-frame points (..., 3) with z > 0."""
    p = np.asarray(points_cam, dtype=np.float64)
    return np.stack([self.fx * p[..., 0] / p[..., 2] + self.cx, self.fy * p[..., 1] / p[..., 2] + self.cy], -1)


def sensor_camera() -> Camera:
  return Camera(SENSOR_WIDTH, SENSOR_HEIGHT, FX, FY, CX, CY)


def scaled_camera(width: int = FRAME_WIDTH, height: int = FRAME_HEIGHT, crop_to_aspect: bool = True) -> Camera:
  """The sensor camera as seen at (width, height): centred aspect crop, then intrinsics scaled."""
  if width <= 0 or height <= 0:
    raise ValueError(f"render size must be positive, got {width}x{height}")
  crop_w, crop_h = float(SENSOR_WIDTH), float(SENSOR_HEIGHT)
  if crop_to_aspect:
    aspect = width / height
    if aspect >= SENSOR_WIDTH / SENSOR_HEIGHT:
      crop_h = SENSOR_WIDTH / aspect
    else:
      crop_w = SENSOR_HEIGHT * aspect
  off_x, off_y = (SENSOR_WIDTH - crop_w) / 2.0, (SENSOR_HEIGHT - crop_h) / 2.0
  sx, sy = width / crop_w, height / crop_h
  return Camera(width, height, FX * sx, FY * sy, (CX - off_x) * sx, (CY - off_y) * sy)
