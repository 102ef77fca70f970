"""Pure-JAX renderer of bronchoscopic views: "real" (textured, lit by the scope's headlight) and "virtual".

Per frame, only the K capsules nearest the camera are traced. Each ray gets the exact exit point of the
union of those capsules (each capsule = a cone frustum plus its two end spheres, three convex pieces with
closed-form ray intervals; the union's exit is the first interval end that no other piece covers), then a
few sphere-tracing steps on the smooth-min SDF move the hit onto the blended surface, whose gradient is
the normal. Analytic intervals replace the ~50 marching steps that rays grazing a long lumen need: that
is what makes >= 200 frames/s possible on two CPU cores.

`render_frames` is jit-compiled once per (camera size, style, K) and vmapped over poses; the same code
runs on an accelerator.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.sim import appearance as appearance_lib
from broncho_jax.sim.camera import Camera, scaled_camera
from broncho_jax.sim.scene import Scene, lumen_sdf, nearest_segments

_INF = 1.0e9


@dataclasses.dataclass(frozen=True)
class RenderConfig:
  width: int = 85
  height: int = 64
  num_nearest: int = 8        # capsules traced per frame (8 changed images by <= 0.001 in the prototype)
  refine_steps: int = 1       # sphere-tracing steps onto the blended surface; 0 = sharp joints, analytic normals
  blend_mm: float = 1.0       # smooth-min blend at joints (rounded carinas)
  far_mm: float = 120.0       # rays longer than this see the dark lumen
  escape_mm: float = 25.0     # depth added to rays that leave through a culled tube end

  @property
  def camera(self) -> Camera:
    return scaled_camera(self.width, self.height)


def _sphere_interval(o, d, c, r):
  w = o - c
  b = jnp.dot(w, d)
  disc = b * b - (jnp.dot(w, w) - r * r)
  s = jnp.sqrt(jnp.maximum(disc, 0.0))
  hit = disc > 0
  return jnp.where(hit, -b - s, _INF), jnp.where(hit, -b + s, -_INF)


def _frustum_interval(o, d, p0, p1, r0, r1):
  """Ray interval inside the cone frustum between the end discs (the frustum is convex: one interval)."""
  axis = p1 - p0
  length = jnp.maximum(jnp.linalg.norm(axis), 1e-6)
  u = axis / length
  k = (r1 - r0) / length                      # radius change per mm along the axis
  w = o - p0
  wu, du = jnp.dot(w, u), jnp.dot(d, u)
  w_perp, d_perp = w - wu * u, d - du * u
  rho0 = r0 + k * wu
  a = jnp.dot(d_perp, d_perp) - k * k * du * du
  b = jnp.dot(w_perp, d_perp) - k * du * rho0   # half of the linear coefficient
  c = jnp.dot(w_perp, w_perp) - rho0 * rho0
  disc = b * b - a * c
  sq = jnp.sqrt(jnp.maximum(disc, 0.0))
  safe_a = jnp.where(jnp.abs(a) < 1e-12, 1e-12, a)
  t_lo = jnp.minimum((-b - sq) / safe_a, (-b + sq) / safe_a)
  t_hi = jnp.maximum((-b - sq) / safe_a, (-b + sq) / safe_a)
  # Slab 0 <= h <= L along the axis.
  safe_du = jnp.where(jnp.abs(du) < 1e-9, 1e-9, du)
  s0, s1 = (0.0 - wu) / safe_du, (length - wu) / safe_du
  in_slab = (wu >= 0) & (wu <= length)
  slab_lo = jnp.where(jnp.abs(du) < 1e-9, jnp.where(in_slab, -_INF, _INF), jnp.minimum(s0, s1))
  slab_hi = jnp.where(jnp.abs(du) < 1e-9, jnp.where(in_slab, _INF, -_INF), jnp.maximum(s0, s1))
  # a > 0: inside the quadric is [t_lo, t_hi]. a < 0 (ray within the cone's half-angle of the axis): it is the
  # complement, of which convexity leaves only one side within the slab.
  pos_lo, pos_hi = jnp.where(disc > 0, t_lo, _INF), jnp.where(disc > 0, t_hi, -_INF)
  left_lo, left_hi = slab_lo, jnp.minimum(slab_hi, t_lo)
  right_lo, right_hi = jnp.maximum(slab_lo, t_hi), slab_hi
  use_left = left_hi > left_lo
  neg_lo = jnp.where(disc > 0, jnp.where(use_left, left_lo, right_lo), slab_lo)
  neg_hi = jnp.where(disc > 0, jnp.where(use_left, left_hi, right_hi), slab_hi)
  q_lo, q_hi = jnp.where(a > 0, pos_lo, neg_lo), jnp.where(a > 0, pos_hi, neg_hi)
  return jnp.maximum(q_lo, slab_lo), jnp.minimum(q_hi, slab_hi)


def _union_exit(o, d, scene: Scene, open_end, far_mm: float):
  """Distance along the ray to the first point outside every capsule (the camera is inside the lumen)."""
  # Start spheres are left out: a child's start sphere lies inside its parent's (wider) end sphere, and the
  # root's faces away from the airway. That makes 2K pieces instead of 3K (the pairwise test is quadratic).
  sphere = jax.vmap(_sphere_interval, in_axes=(None, None, 0, 0))
  frustum = jax.vmap(_frustum_interval, in_axes=(None, None, 0, 0, 0, 0))
  lo1, hi1 = sphere(o, d, scene.p1, scene.r1)
  lo2, hi2 = frustum(o, d, scene.p0, scene.p1, scene.r0, scene.r1)
  lo, hi = jnp.concatenate([lo1, lo2]), jnp.concatenate([hi1, hi2])
  valid = hi > jnp.maximum(lo, 0.0)
  # An interval end is the union's exit if no other piece covers the point just past it.
  covered = (lo[None, :] <= hi[:, None]) & (hi[None, :] > hi[:, None] + 1e-4) & valid[None, :]
  exits = jnp.where(valid & ~jnp.any(covered, axis=1) & (hi > 0), hi, _INF)
  piece = jnp.argmin(exits)
  k = scene.p0.shape[0]
  # Leaving through the end of a tube whose continuation was culled: the airway goes on out of sight.
  escaped = (piece < k) & open_end[piece % k]
  return jnp.minimum(exits[piece], far_mm), piece, escaped


def _piece_normal(x, piece, scene: Scene):
  """Outward normal of the sharp union at x on piece `piece` (< K: end sphere, else frustum)."""
  k = scene.p0.shape[0]
  i = piece % k
  p0, p1, r0, r1 = scene.p0[i], scene.p1[i], scene.r0[i], scene.r1[i]
  axis = p1 - p0
  length = jnp.maximum(jnp.linalg.norm(axis), 1e-6)
  u = axis / length
  radial = x - p0 - jnp.dot(x - p0, u) * u
  radial = radial / jnp.maximum(jnp.linalg.norm(radial), 1e-6)
  cone = radial - (r1 - r0) / length * u       # the wall of a narrowing tube leans towards the axis
  n = jnp.where(piece < k, x - p1, cone)
  return n / jnp.maximum(jnp.linalg.norm(n), 1e-6)


def _trace_ray(o, d, near: Scene, open_end, cfg: RenderConfig):
  t, piece, escaped = _union_exit(o, d, near, open_end, cfg.far_mm)
  # An escaped ray is shaded as a wall facing the camera one `escape_mm` further on: the deep lumen fades
  # out smoothly instead of ending in a black disc with a hard rim.
  t_escape = jnp.minimum(t + cfg.escape_mm, cfg.far_mm)
  t, normal, x = _hit(o, d, t, piece, near, cfg)
  return jnp.where(escaped, t_escape, t), jnp.where(escaped, o + t_escape * d, x), jnp.where(escaped, d, normal)


def _hit(o, d, t, piece, near: Scene, cfg: RenderConfig):
  """(t, normal, point) on the wall: analytic for sharp joints, else refined onto the blended surface."""
  if cfg.refine_steps == 0:
    x = o + t * d
    return t, _piece_normal(x, piece, near), x
  sdf = functools.partial(lumen_sdf, near, blend_mm=cfg.blend_mm)

  def refine(carry, _):
    # The blended lumen is a superset of the sharp one, so the SDF is <= 0 here: march outwards. The gradient
    # of the last step is the normal (the point moves by well under a millimetre, the normal hardly at all).
    t, _ = carry
    value, g = jax.value_and_grad(sdf)(o + t * d)
    return (jnp.minimum(t - jnp.minimum(value, 0.0), cfg.far_mm), g), None

  (t, g), _ = jax.lax.scan(refine, (t, jnp.zeros(3, t.dtype)), None, length=cfg.refine_steps)
  return t, g / jnp.maximum(jnp.linalg.norm(g), 1e-6), o + t * d  # normal points outward, into tissue


def _render_one(scene: Scene, position, rotation, params, key, scale, *, cfg: RenderConfig, style: str, rays_cam,
                center):
  # Respiration scales the airway by `scale` about `center`. Rendering the scaled airway from p equals
  # rendering the rest airway from c + (p - c) / scale with distances times `scale`; the texture then stays
  # attached to the tissue, as it should.
  position = center + (position - center) / scale
  near, open_end = nearest_segments(scene, position, cfg.num_nearest, rotation[:, 2])
  dirs = rays_cam.reshape(-1, 3) @ rotation.T                  # world-frame ray directions (P, 3)
  t, x, n = jax.vmap(_trace_ray, in_axes=(None, 0, None, None, None))(position, dirs, near, open_end, cfg)
  t = jnp.where(t >= cfg.far_mm - 1e-3, t, t * scale)
  shade = appearance_lib.shade_real if style == "real" else appearance_lib.shade_virtual
  rgb = shade(params, t, x, n, dirs, far_mm=cfg.far_mm)
  image = rgb.reshape(cfg.height, cfg.width, 3)
  if style == "real":
    image = appearance_lib.camera_effects(params, image, key, cfg.camera)
  return jnp.clip(image, 0.0, 1.0), t.reshape(cfg.height, cfg.width)


@functools.partial(jax.jit, static_argnames=("cfg", "style"))
def render_frames(scene: Scene, positions, rotations, params, keys, breath_scale=None, breath_center=None, *,
                  cfg: RenderConfig = RenderConfig(), style: str = "real"):
  """Images (B, H, W, 3) float32 in [0, 1] and depth along the ray (B, H, W) mm, for B poses.

  positions (B, 3) mm, rotations (B, 3, 3) world_from_camera, params an `appearance.Appearance`, keys (B,)
  PRNG keys (sensor noise). `style` is "real" or "virtual". Respiration: `breath_scale` (B,) scales the
  airway about `breath_center` (3,) (e.g. the carina) per frame; None renders the airway at rest.
  """
  if style not in ("real", "virtual"):
    raise ValueError(f"style must be 'real' or 'virtual', got {style!r}")
  b = positions.shape[0]
  scale = jnp.ones((b,), jnp.float32) if breath_scale is None else jnp.asarray(breath_scale, jnp.float32)
  center = jnp.zeros(3, jnp.float32) if breath_center is None else jnp.asarray(breath_center, jnp.float32)
  rays = jnp.asarray(cfg.camera.ray_directions())
  fn = functools.partial(_render_one, cfg=cfg, style=style, rays_cam=rays, center=center)
  return jax.vmap(fn, in_axes=(None, 0, 0, None, 0, 0))(scene, positions, rotations, params, keys, scale)


def to_uint8(images) -> jax.Array:
  return jnp.round(jnp.clip(images, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def render_chunked(scene: Scene, positions, rotations, params, keys, breath_scale=None, breath_center=None, *,
                   chunk: int, cfg: RenderConfig = RenderConfig(), style: str = "real", post=None) -> np.ndarray:
  """uint8 frames (N, H, W, 3) of N poses, rendered `chunk` at a time so every call has one shape (one
  compile for any N). The last chunk wraps around to the first poses and is trimmed, so frame i always gets
  keys[i] (N typed PRNG keys) whatever N is. `post(images, idx)` may transform each chunk's float images
  (e.g. a domain's scene artifacts) before quantisation."""
  positions, rotations = np.asarray(positions, np.float32), np.asarray(rotations, np.float32)
  n = len(positions)
  scale = np.ones(n, np.float32) if breath_scale is None else np.asarray(breath_scale, np.float32)
  out = []
  for start in range(0, n, chunk):
    idx = np.arange(start, start + chunk) % n
    img, _ = render_frames(scene, positions[idx], rotations[idx], params, keys[idx], scale[idx], breath_center,
                           cfg=cfg, style=style)
    if post is not None:
      img = post(img, idx)
    out.append(np.asarray(to_uint8(img))[: min(chunk, n - start)])
  return np.concatenate(out)
