"""Camera poses: position (mm) + rotation world_from_camera, with quaternion conversion.

Camera frame is OpenCV's (x right, y down, z forward). Rotations are plain 3x3 matrices inside the
simulator; episodes store quaternions (w, x, y, z). Radians appear only inside these helpers.
"""
from __future__ import annotations

import numpy as np


def rot_x(deg: float) -> np.ndarray:
  """Rotation about the camera x axis; +deg turns the view up (towards -y)."""
  a = np.deg2rad(deg)
  c, s = np.cos(a), np.sin(a)
  # Maps z=(0,0,1) to (0, -sin, cos): positive angles look up in the image.
  return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> np.ndarray:
  """Rotation about the camera y axis; +deg turns the view right (towards +x)."""
  a = np.deg2rad(deg)
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> np.ndarray:
  """Roll about the optical axis."""
  a = np.deg2rad(deg)
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_rotation(forward, up_hint=(0.0, 1.0, 0.0)) -> np.ndarray:
  """world_from_camera rotation whose z axis is `forward` and whose image-up (-y) is as close to `up_hint`."""
  z = np.asarray(forward, np.float64)
  z = z / np.linalg.norm(z)
  up = np.asarray(up_hint, np.float64)
  if abs(np.dot(up, z)) > 0.99:  # degenerate hint: pick any perpendicular
    up = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
  y = -(up - np.dot(up, z) * z)
  y /= np.linalg.norm(y)
  x = np.cross(y, z)
  return np.stack([x, y, z], axis=1)


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
  """Unit quaternion (w, x, y, z) with w >= 0 for a rotation matrix (Shepperd's method)."""
  m = np.asarray(r, np.float64)
  tr = np.trace(m)
  if tr > 0:
    s = np.sqrt(tr + 1.0) * 2
    q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
  elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
    s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
    q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
  elif m[1, 1] > m[2, 2]:
    s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
    q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
  else:
    s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
    q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
  q = np.asarray(q)
  q /= np.linalg.norm(q)
  return q if q[0] >= 0 else -q


def matrix_from_quat(q) -> np.ndarray:
  """Unit quaternions (..., 4) w, x, y, z -> world_from_camera rotations (..., 3, 3); one (4,) gives (3, 3)."""
  q = np.asarray(q, np.float64)
  w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
  return np.stack([
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], axis=-2)


def angle_between_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
  """Geodesic angle between two rotations, degrees."""
  c = (np.trace(np.asarray(r_a).T @ np.asarray(r_b)) - 1.0) / 2.0
  return float(np.rad2deg(np.arccos(np.clip(c, -1.0, 1.0))))


def orthonormalize(r: np.ndarray) -> np.ndarray:
  """Nearest rotation (SVD), to stop drift after many composed steps."""
  u, _, vt = np.linalg.svd(r)
  m = u @ vt
  if np.linalg.det(m) < 0:
    u[:, -1] *= -1
    m = u @ vt
  return m
