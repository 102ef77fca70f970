"""The expert oracle: for a (tip pose, subgoal) pair, the expert action and the set of acceptable actions.

It follows the planned centerline: the tip is projected onto the path searching only a window around its
last progress (so it never jumps to a sibling branch that passes close by), a look-ahead point a few
millimetres on gives the heading error as yaw/pitch in the camera frame, and the subgoal's arc length gives
how far is left. Acceptable actions come from four independent primitives (translation, horizontal bend,
vertical bend, switch), so a set has 1-4 members and never an opposed pair. The label is switch when the
subgoal is reached, else the bend on the larger error, else the translation. A no-progress guard widens the
dead band when the tip has not advanced for a while, which stops up/down oscillation in lumens barely
wider than the scope. Pure JAX: vmapped over scopes in the batched environment.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from broncho_jax import actions as A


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


def expert_decision(path: PathArrays, carry: OracleCarry, position, rotation, subgoal_s,
                    cfg: OracleConfig = OracleConfig()) -> tuple[OracleOutput, OracleCarry]:
  """The expert's action and acceptable set toward the subgoal at arc length `subgoal_s`."""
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
  acceptable = jnp.stack([forward, backward, left, right, up, down, reached])

  bend_h = jnp.where(yaw > 0, A.Action.RIGHT, A.Action.LEFT)
  bend_v = jnp.where(pitch > 0, A.Action.UP, A.Action.DOWN)
  h_ok, v_ok = left | right, up | down
  bend = jnp.where(h_ok & (~v_ok | (jnp.abs(yaw) >= jnp.abs(pitch))), bend_h, bend_v)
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
