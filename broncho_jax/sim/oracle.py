"""The expert oracle: for a (tip pose, subgoal) pair, the expert action and the set of acceptable actions.

It follows the planned centerline: the tip is projected onto the path searching only a window around its
last progress (so it never jumps to a sibling branch that passes close by), a look-ahead point a few
millimetres on gives the heading error as yaw/pitch in the camera frame, and the subgoal's arc length gives
how far is left. Acceptable actions come from four independent primitives (translation, horizontal bend,
vertical bend, switch), so a set has 1-4 members and never an opposed pair. The label is switch when the
subgoal is reached, else the bend on the larger error, else the translation. A no-progress guard widens the
dead band when the tip has not advanced for a while, which stops up/down oscillation in lumens barely
wider than the scope. Pure JAX: vmapped over scopes in the batched environment.

The wall (given the scene): heading errors alone say nothing about a tip that drifted off-centre -- a
forward along the wall keeps the look-ahead point in the dead band while the tip slides on the mucosa. So
forward is acceptable only if the step ends at least `wall_margin_mm` clear of where the kinematics count a
contact (or moves the tip away from the wall); otherwise the bend that turns the optical axis toward the
lumen (against the wall's normal) is acceptable and is the label, replacing any bend of that axis toward the
wall. A heading bend is acceptable only if the forward after it would be clear too. The margin (0.4 mm) is a fifth of a forward step: a step along an axis tilted 12 deg toward the wall
(under one and a half bends) closes it, so the expert turns before contact instead of after.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from broncho_jax import actions as A
from broncho_jax.sim.scene import lumen_sdf


@dataclasses.dataclass(frozen=True)
class OracleConfig:
  lookahead_mm: float = 6.0
  deadband_deg: float = 4.5          # bends acceptable above this heading error (half a bend step)
  switch_angle_deg: float = 9.0      # subgoal reached only if heading error is below this
  reach_mm: float = 1.0              # ... and no more than this far short of the subgoal
  overshoot_mm: float = 4.0          # backward acceptable only past this overshoot
  forward_max_angle_deg: float = 30.0  # no forward while facing the wall
  window_back: int = 8               # path samples searched behind / ahead of the last progress
  window_ahead: int = 16
  stuck_steps: int = 10              # steps without progress before the dead band widens
  # The wall (with a scene): kinematics.ScopeSpec's contact threshold (tip radius - wall compliance) and blend.
  wall_clearance_mm: float = 1.3
  wall_margin_mm: float = 0.4         # see the module docstring
  blend_mm: float = 1.0
  step_mm: float = A.TRANSLATION_STEP_MM


class PathArrays(NamedTuple):
  """A planned centerline, padded to a fixed length with its last point (so paths batch)."""
  points: jax.Array      # (M, 3) mm
  s: jax.Array           # (M,) arc length, mm
  radius: jax.Array      # (M,) lumen radius, mm
  branch: jax.Array      # (M,) int32 branch id
  generation: jax.Array  # (M,) int32
  count: jax.Array       # () int32 valid samples


class OracleCarry(NamedTuple):
  progress: jax.Array    # () int32 index into the path
  best_s: jax.Array      # () furthest arc length reached
  stuck: jax.Array       # () int32 steps since best_s last grew


class OracleOutput(NamedTuple):
  action: jax.Array      # () int32 expert label
  acceptable: jax.Array  # (7,) bool
  yaw_deg: jax.Array     # heading error to the look-ahead point, + = right
  pitch_deg: jax.Array   # + = up
  remaining_mm: jax.Array  # subgoal arc length minus the tip's


def initial_carry(path: PathArrays, position) -> OracleCarry:
  d = jnp.linalg.norm(path.points - position, axis=-1)
  d = jnp.where(jnp.arange(path.points.shape[0]) < path.count, d, jnp.inf)
  i = jnp.argmin(d).astype(jnp.int32)
  return OracleCarry(i, path.s[i], jnp.zeros((), jnp.int32))


def project(path: PathArrays, carry: OracleCarry, position, cfg: OracleConfig) -> jax.Array:
  """Index of the nearest path sample within the window around the last progress."""
  offsets = jnp.arange(-cfg.window_back, cfg.window_ahead + 1)
  idx = jnp.clip(carry.progress + offsets, 0, path.count - 1)
  d = jnp.linalg.norm(path.points[idx] - position, axis=-1)
  return idx[jnp.argmin(d)].astype(jnp.int32)


def heading_errors(path: PathArrays, progress, position, rotation, lookahead_mm):
  """Yaw (+right) and pitch (+up) in degrees from the optical axis to the look-ahead point."""
  target_s = path.s[progress] + lookahead_mm
  j = jnp.clip(jnp.searchsorted(path.s[:path.points.shape[0]], target_s), 0, path.count - 1)
  # Past the end of the path, keep looking along the last segment's direction.
  end_dir = path.points[path.count - 1] - path.points[jnp.maximum(path.count - 3, 0)]
  end_dir = end_dir / jnp.maximum(jnp.linalg.norm(end_dir), 1e-6)
  beyond = target_s - path.s[path.count - 1]
  look = jnp.where(beyond > 0, path.points[path.count - 1] + end_dir * jnp.maximum(beyond, 0.0), path.points[j])
  v = rotation.T @ (look - position)
  yaw = jnp.rad2deg(jnp.arctan2(v[0], v[2]))
  pitch = jnp.rad2deg(jnp.arctan2(-v[1], v[2]))
  return yaw, pitch


def wall_guard(scene, position, rotation, cfg: OracleConfig):
  """(forward keeps clear of a side wall, each bend keeps the next forward clear (4,) bool in the order
  left, right, up, down, the inward bend (7,) one-hot or zeros, its axis: 0 horizontal, 1 vertical).

  A move is clear when a forward step after it ends `wall_margin_mm` beyond the contact threshold, or
  farther from the wall than the tip is now. Only a wall beside the tip counts (its normal at least 30 deg
  off the optical axis): a wall straight ahead is the heading rule's business, and its normal says nothing
  about which way to turn. `scene` None (no geometry given): everything is clear and no bend is asked for.
  """
  if scene is None:
    return jnp.asarray(True), jnp.ones(4, bool), jnp.zeros(A.NUM_ACTIONS, bool), jnp.asarray(0)
  sdf = lambda x: lumen_sdf(scene, x, cfg.blend_mm)  # noqa: E731
  wall_now = -sdf(position)
  inward = -jax.grad(sdf)(position)
  c = rotation.T @ (inward / jnp.maximum(jnp.linalg.norm(inward), 1e-6))   # camera frame: x right, y down
  side = jnp.hypot(c[0], c[1]) >= 0.5

  def clear_along(axis_cam):
    wall_next = -sdf(position + cfg.step_mm * (rotation @ axis_cam))
    return (wall_next >= cfg.wall_clearance_mm + cfg.wall_margin_mm) | (wall_next > wall_now + 1e-3) | ~side

  sa, ca = jnp.sin(jnp.deg2rad(A.BEND_STEP_DEG)), jnp.cos(jnp.deg2rad(A.BEND_STEP_DEG))
  clear = clear_along(jnp.asarray([0.0, 0.0, 1.0]))
  # The optical axis after one bend (kinematics: left/right about camera y, up/down about x, y pointing down).
  after = jnp.stack([jnp.stack([-sa, 0.0, ca]), jnp.stack([sa, 0.0, ca]), jnp.stack([0.0, -sa, ca]),
                     jnp.stack([0.0, sa, ca])])
  bend_clear = jax.vmap(clear_along)(after)
  horizontal = jnp.abs(c[0]) >= jnp.abs(c[1])
  bend = jnp.where(horizontal, jnp.where(c[0] > 0, A.Action.RIGHT, A.Action.LEFT),
                   jnp.where(c[1] < 0, A.Action.UP, A.Action.DOWN))
  one_hot = (jnp.arange(A.NUM_ACTIONS) == bend) & ~clear
  return clear, bend_clear, one_hot, jnp.where(horizontal, 0, 1)


def expert_decision(path: PathArrays, carry: OracleCarry, position, rotation, subgoal_s,
                    cfg: OracleConfig = OracleConfig(), scene=None) -> tuple[OracleOutput, OracleCarry]:
  """The expert's action and acceptable set toward the subgoal at arc length `subgoal_s`; with the `scene`
  (sim.scene.Scene) the labels also keep the tip off the wall (module docstring)."""
  progress = project(path, carry, position, cfg)
  s_tip = path.s[progress]
  best_s = jnp.maximum(carry.best_s, s_tip)
  stuck = jnp.where(s_tip > carry.best_s + 0.25, 0, carry.stuck + 1).astype(jnp.int32)
  yaw, pitch = heading_errors(path, progress, position, rotation, cfg.lookahead_mm)
  remaining = subgoal_s - s_tip

  # A scope that has not advanced for a while is likely oscillating in a tight lumen: ask for more error
  # before bending again, so translation gets its turn.
  band = cfg.deadband_deg * jnp.where(stuck >= cfg.stuck_steps, 2.0, 1.0)
  err = jnp.maximum(jnp.abs(yaw), jnp.abs(pitch))
  reached = (remaining <= cfg.reach_mm) & (err < cfg.switch_angle_deg)
  forward = (remaining > cfg.reach_mm) & (err < cfg.forward_max_angle_deg)
  backward = remaining < -cfg.overshoot_mm
  right, left = yaw > band, yaw < -band
  up, down = pitch > band, pitch < -band
  clear, bend_clear, inward, inward_axis = wall_guard(scene, position, rotation, cfg)
  forward = forward & clear
  # A heading bend that would aim the next step into the wall waits: a forward (clear) first moves the tip
  # off it. Without this the inward bend and the heading bend undo each other cycle after cycle.
  left, right, up, down = left & bend_clear[0], right & bend_clear[1], up & bend_clear[2], down & bend_clear[3]
  # Near the wall the inward bend replaces the heading bends of its axis (never an opposed pair).
  wall = ~clear
  left, right = (jnp.where(wall & (inward_axis == 0), inward[A.Action.LEFT], left),
                 jnp.where(wall & (inward_axis == 0), inward[A.Action.RIGHT], right))
  up, down = (jnp.where(wall & (inward_axis == 1), inward[A.Action.UP], up),
              jnp.where(wall & (inward_axis == 1), inward[A.Action.DOWN], down))
  acceptable = jnp.stack([forward, backward, left, right, up, down, reached])

  bend_h = jnp.where(yaw > 0, A.Action.RIGHT, A.Action.LEFT)
  bend_v = jnp.where(pitch > 0, A.Action.UP, A.Action.DOWN)
  h_ok, v_ok = left | right, up | down
  bend = jnp.where(h_ok & (~v_ok | (jnp.abs(yaw) >= jnp.abs(pitch))), bend_h, bend_v)
  bend = jnp.where(wall, jnp.argmax(inward), bend)
  translate = jnp.where(backward, A.Action.BACKWARD, A.Action.FORWARD)
  action = jnp.where(reached, A.Action.SWITCH, jnp.where(h_ok | v_ok, bend, translate))
  # Never an empty set: with nothing flagged (aligned, short of the subgoal, heading in the dead band but
  # above the switch angle cannot happen; facing the wall at > 30 deg always flags a bend) the label
  # itself is the one acceptable action.
  acceptable = acceptable | (jnp.arange(A.NUM_ACTIONS) == action) & ~jnp.any(acceptable)
  out = OracleOutput(action.astype(jnp.int32), acceptable, yaw, pitch, remaining)
  return out, OracleCarry(progress, best_s, stuck)


def pose_goal_acceptable(position, rotation, goal_position, goal_rotation, cfg: OracleConfig = OracleConfig()):
  """Acceptable actions from a pose toward a goal pose (no path): for exploration triplets.

  Heading errors are those of the goal's optical axis seen in the current camera frame; translation is the
  goal's offset along the current optical axis. Same primitives and thresholds as `expert_decision`.
  """
  fwd_goal = rotation.T @ goal_rotation[:, 2]
  yaw = jnp.rad2deg(jnp.arctan2(fwd_goal[0], fwd_goal[2]))
  pitch = jnp.rad2deg(jnp.arctan2(-fwd_goal[1], fwd_goal[2]))
  along = jnp.dot(goal_position - position, rotation[:, 2])
  err = jnp.maximum(jnp.abs(yaw), jnp.abs(pitch))
  reached = (jnp.abs(along) <= cfg.reach_mm) & (err < cfg.deadband_deg)
  acceptable = jnp.stack([along > cfg.reach_mm, along < -cfg.reach_mm, yaw < -cfg.deadband_deg,
                          yaw > cfg.deadband_deg, pitch > cfg.deadband_deg, pitch < -cfg.deadband_deg, reached])
  return acceptable
