"""Scope kinematics: the 7 discrete actions applied to the tip pose, with wall contact and bending limits.

The tip is a camera at `position` with orientation `rotation` (world_from_camera). Translations move it
2 mm along the optical axis; bends rotate it 9 deg about the camera's own axes (left/right about y,
up/down about x). The two articulation counters (`bend_deg`: horizontal, vertical) accumulate the commanded
bends and are held inside the actuator's bending range: a bend that would leave it is refused (no motion),
exactly as a motor at its limit. The shaft follows the tip into the airway (follow-the-leader), so advancing
relaxes the articulation: each forward millimetre removes 1/`bending_section_mm` of it, as the shaft behind
takes up the curve. Without that, every path that turns more than 130 deg in total would be unreachable. The tip never leaves the lumen: a translation whose end point would bring
the tip wall closer than the scope radius slides along the wall, and stops where sliding does not help;
each such event counts as a contact. All of it is pure JAX, so many scopes step in one vmapped, jitted call.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from broncho_jax import actions as A
from broncho_jax.sim.scene import Scene, lumen_sdf


@dataclasses.dataclass(frozen=True)
class ScopeSpec:
  translation_mm: float = A.TRANSLATION_STEP_MM
  bend_deg: float = A.BEND_STEP_DEG
  bending_range_deg: tuple[float, float] = A.BENDING_RANGE_DEG
  tip_radius_mm: float = A.SCOPE_DIAMETER_MM / 2
  # The airway wall gives a little under the tip: the tip centre may come this much closer than its radius
  # before the motion counts as blocked. Planned paths still end where the lumen admits the full 4.2 mm.
  wall_compliance_mm: float = 0.8
  blend_mm: float = 1.0
  bending_section_mm: float = 25.0  # length over which the shaft takes up the articulation when advancing

  @property
  def clearance_mm(self) -> float:
    return self.tip_radius_mm - self.wall_compliance_mm


class ScopeState(NamedTuple):
  position: jax.Array   # (3,) mm
  rotation: jax.Array   # (3, 3) world_from_camera
  bend_deg: jax.Array   # (2,) commanded articulation: horizontal (right +), vertical (up +)
  contacts: jax.Array   # () int32, wall contacts so far


class StepInfo(NamedTuple):
  contact: jax.Array    # () bool: the wall blocked or deflected this motion
  limited: jax.Array    # () bool: a bend was refused at the bending-range limit
  moved_mm: jax.Array   # () distance the tip moved


def initial_state(position, rotation) -> ScopeState:
  return ScopeState(jnp.asarray(position, jnp.float32), jnp.asarray(rotation, jnp.float32),
                    jnp.zeros(2, jnp.float32), jnp.zeros((), jnp.int32))


def _axis_rotation(axis: int, deg):
  """Rotation about camera axis 0 (x: +deg looks up) or 1 (y: +deg looks right)."""
  a = jnp.deg2rad(deg)
  c, s = jnp.cos(a), jnp.sin(a)
  one, zero = jnp.ones_like(a), jnp.zeros_like(a)
  if axis == 0:
    return jnp.stack([jnp.stack([one, zero, zero]), jnp.stack([zero, c, -s]), jnp.stack([zero, s, c])])
  return jnp.stack([jnp.stack([c, zero, s]), jnp.stack([zero, one, zero]), jnp.stack([-s, zero, c])])


def _orthonormalize(r):
  # Gram-Schmidt on the forward axis first, so thousands of composed bends never skew the camera.
  z = r[:, 2] / jnp.linalg.norm(r[:, 2])
  x = r[:, 0] - jnp.dot(r[:, 0], z) * z
  x = x / jnp.linalg.norm(x)
  return jnp.stack([x, jnp.cross(z, x), z], axis=1)


def clearance_ok(scene: Scene, x, spec: ScopeSpec):
  return lumen_sdf(scene, x, spec.blend_mm) <= -spec.clearance_mm


def _translate(scene: Scene, state: ScopeState, delta, spec: ScopeSpec):
  """End position of a translation by `delta`: straight if clear, else slid along the wall, else unmoved."""
  sdf = lambda x: lumen_sdf(scene, x, spec.blend_mm)  # noqa: E731
  target = state.position + delta
  straight_ok = sdf(target) <= -spec.clearance_mm
  g = jax.grad(sdf)(target)
  g = g / jnp.maximum(jnp.linalg.norm(g), 1e-6)
  # Remove the part of the motion that pushes into the wall, then pull the tip back to the clearance
  # surface along the wall normal (what a flexible tip does when it meets the mucosa at an angle).
  slid = state.position + delta - jnp.maximum(jnp.dot(delta, g), 0.0) * g
  slid = slid - jnp.maximum(sdf(slid) + spec.clearance_mm, 0.0) * g
  slide_ok = (sdf(slid) <= -spec.clearance_mm) & (jnp.dot(slid - state.position, delta) > 0.0)
  new = jnp.where(straight_ok, target, jnp.where(slide_ok, slid, state.position))
  return new, ~straight_ok


def step_scope(scene: Scene, state: ScopeState, action, spec: ScopeSpec = ScopeSpec()):
  """(new state, StepInfo) after one action (an int32 in the Action enum; SWITCH does not move the tip)."""
  action = jnp.asarray(action, jnp.int32)
  forward_axis = state.rotation[:, 2]
  sign = jnp.where(action == A.Action.FORWARD, 1.0, -1.0)
  is_translation = (action == A.Action.FORWARD) | (action == A.Action.BACKWARD)
  moved_pos, blocked = _translate(scene, state, sign * spec.translation_mm * forward_axis, spec)

  # Bends: horizontal (LEFT -, RIGHT +) about camera y; vertical (UP +, DOWN -) about camera x.
  horizontal = (action == A.Action.LEFT) | (action == A.Action.RIGHT)
  vertical = (action == A.Action.UP) | (action == A.Action.DOWN)
  bend_sign = jnp.where((action == A.Action.RIGHT) | (action == A.Action.UP), 1.0, -1.0)
  delta_bend = jnp.stack([jnp.where(horizontal, bend_sign, 0.0), jnp.where(vertical, bend_sign, 0.0)])
  new_bend = state.bend_deg + spec.bend_deg * delta_bend
  lo, hi = spec.bending_range_deg
  in_range = jnp.all((new_bend >= lo) & (new_bend <= hi))
  is_bend = horizontal | vertical
  do_bend = is_bend & in_range
  rot_h = _axis_rotation(1, jnp.where(horizontal & do_bend, bend_sign * spec.bend_deg, 0.0))
  rot_v = _axis_rotation(0, jnp.where(vertical & do_bend, bend_sign * spec.bend_deg, 0.0))
  rotation = _orthonormalize(state.rotation @ rot_h @ rot_v)

  position = jnp.where(is_translation, moved_pos, state.position)
  contact = is_translation & blocked
  advanced = jnp.where(action == A.Action.FORWARD, jnp.linalg.norm(position - state.position), 0.0)
  relaxed = state.bend_deg * jnp.maximum(1.0 - advanced / spec.bending_section_mm, 0.0)
  new_state = ScopeState(
      position=position,
      rotation=jnp.where(do_bend, rotation, state.rotation),
      bend_deg=jnp.where(do_bend, new_bend, relaxed),
      contacts=state.contacts + contact.astype(jnp.int32),
  )
  info = StepInfo(contact=contact, limited=is_bend & ~in_range,
                  moved_mm=jnp.linalg.norm(position - state.position))
  return new_state, info


step_scopes = jax.jit(jax.vmap(step_scope, in_axes=(None, 0, 0, None)), static_argnums=3)
"""Batched step: a ScopeState with a leading batch axis, actions (B,)."""
