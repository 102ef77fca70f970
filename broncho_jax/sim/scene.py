"""The airway as the renderer and the kinematics see it: tapered capsules and their signed distance.

`Scene` is a pytree of flat arrays (one row per branch), padded to a bucket size so one compiled
renderer serves every tree of similar size. Distances are "lumen" signed distances: negative inside
the airway, zero on the wall, positive in tissue. Joints are blended with a polynomial smooth minimum
(`blend_mm`), which rounds carinas the way real ones are rounded; the same function drives wall contact
in the kinematics, so what the camera shows and where the scope stops agree.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.sim.tree import AirwayTree

# Padding segments sit far away with a tiny radius: culling never picks them near a real airway.
_FAR_MM = 1.0e6
_BUCKET = 64


class Scene(NamedTuple):
  p0: jax.Array      # (N, 3) mm
  p1: jax.Array      # (N, 3) mm
  r0: jax.Array      # (N,) mm
  r1: jax.Array      # (N,) mm
  parent: jax.Array  # (N,) int32 row of the parent capsule, -1 root, -2 padding
  leaf: jax.Array    # (N,) bool: no children in the tree (its end is a real blind end)


def scene_from_tree(tree: AirwayTree, bucket: int = _BUCKET) -> Scene:
  """Capsule arrays of a tree, padded up to a multiple of `bucket` rows (float32)."""
  arrays = tree.capsule_arrays()
  n = len(tree)
  n_pad = int(np.ceil(n / bucket) * bucket) - n
  far = np.tile(np.array([[_FAR_MM, _FAR_MM, _FAR_MM]], np.float32), (n_pad, 1))
  far = far + np.arange(n_pad, dtype=np.float32)[:, None] * 10.0  # distinct, so no degenerate ties
  parents = np.asarray([b.parent for b in tree.branches] + [-2] * n_pad, np.int32)
  leaf = np.asarray([not b.children for b in tree.branches] + [True] * n_pad)
  return Scene(
      p0=jnp.asarray(np.concatenate([arrays["p0"], far])),
      p1=jnp.asarray(np.concatenate([arrays["p1"], far + 1.0])),
      r0=jnp.asarray(np.concatenate([arrays["r0"], np.full(n_pad, 0.01, np.float32)])),
      r1=jnp.asarray(np.concatenate([arrays["r1"], np.full(n_pad, 0.01, np.float32)])),
      parent=jnp.asarray(parents), leaf=jnp.asarray(leaf),
  )


def scale_scene(scene: Scene, center, factor) -> Scene:
  """The scene scaled by `factor` about `center` (respiration: 1 + A sin(2 pi t / T))."""
  c = jnp.asarray(center, jnp.float32)
  return scene._replace(p0=c + (scene.p0 - c) * factor, p1=c + (scene.p1 - c) * factor, r0=scene.r0 * factor,
                        r1=scene.r1 * factor)


def capsule_distances(scene: Scene, x: jax.Array) -> jax.Array:
  """Signed distance of point x (3,) to each tapered capsule's wall (N,); negative inside."""
  axis = scene.p1 - scene.p0
  length = jnp.linalg.norm(axis, axis=-1)
  u = axis / jnp.maximum(length, 1e-6)[:, None]
  h = jnp.clip(jnp.sum((x - scene.p0) * u, axis=-1), 0.0, length)
  closest = scene.p0 + h[:, None] * u
  radius = scene.r0 + (scene.r1 - scene.r0) * h / jnp.maximum(length, 1e-6)
  return jnp.linalg.norm(x - closest, axis=-1) - radius


def smooth_union(d: jax.Array, blend_mm: float) -> jax.Array:
  """Polynomial smooth minimum of the two nearest walls (last axis).

  Only where two tubes meet within `blend_mm` does the lumen grow, by at most blend/4; elsewhere this is
  the exact minimum. Two terms suffice at branchings and cost two reductions instead of an exp per tube.
  """
  first = jnp.min(d, axis=-1)
  second = jnp.min(jnp.where(d <= first[..., None], jnp.inf, d), axis=-1)
  second = jnp.where(jnp.isfinite(second), second, first + blend_mm)
  h = jnp.maximum(blend_mm - (second - first), 0.0) / blend_mm
  return first - h * h * blend_mm * 0.25


def lumen_sdf(scene: Scene, x: jax.Array, blend_mm: float = 1.0) -> jax.Array:
  """Signed distance from x (3,) to the airway wall: negative inside the lumen."""
  return smooth_union(capsule_distances(scene, x), blend_mm)


def nearest_segments(scene: Scene, position: jax.Array, k: int, forward=None,
                     lookahead_mm: float = 15.0) -> tuple[Scene, jax.Array]:
  """The k capsules nearest to `position` (what one frame's rays need to see), and which of their ends open
  into airway that culling left out (k,) bool: a ray leaving through such an end sees lumen, not a wall.

  With `forward`, distance is the smaller of that to the camera and to a point `lookahead_mm` ahead, so the
  branches the camera looks into win over those behind it.
  """
  d = capsule_distances(scene, position)
  if forward is not None:
    d = jnp.minimum(d, capsule_distances(scene, position + lookahead_mm * forward))
  _, idx = jax.lax.top_k(-d, k)
  near = jax.tree.map(lambda a: a[idx], scene)
  has_child_here = jnp.any(near.parent[None, :] == idx[:, None], axis=1)
  return near, ~near.leaf & ~has_child_here


def containing_segment(scene: Scene, x) -> jax.Array:
  """Index of the capsule whose wall is farthest outside x (the branch the point is "in")."""
  return jnp.argmin(capsule_distances(scene, jnp.asarray(x, jnp.float32)))
