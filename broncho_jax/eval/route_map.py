"""The topological map of a planned route for hierarchy "ours": virtual views and planned actions per node.

A node is one step of the plan's planning flight (sim/planner.py `planning_flight`, the expert flown on the
preoperative geometry). Each node holds `V` *views*: view 0 is the flight's own pose; views 1.. are that pose
after a few bends (`off_route`, e.g. one bend left), i.e. where a scope that turned off the planned line would
be. Each view carries the planned action *from that pose*: the same path-following rule that produced the
flight (sim/oracle.py `expert_decision` on the plan's centreline, toward the node's active subgoal), evaluated
at the virtual pose. Nothing here reads the live scope: it is preoperative, like the flight itself, and a
deployed system with the CT, its centreline and a renderer can build it the same way. What the live side adds
is only the image match (agents/navigator.py relocalises the live frame among these views).

Why the off-route views. With only the flight's poses, the node's action is the one the plan needed *on* its
line. A reactive agent whose left/right is mirrored at a split turns the scope off that line; from there the
correct action is the turn back, which no on-line node holds (on RB1's mirrored flight, 203 of 207 near-split
cycles whose expert label was left/right had it at no node within 8 of the match). A view of the node after
one or two wrong bends matches the over-turned live frame and carries the turn back.

Maps are cached per (plan, off_route): the curve flies every row and method on one environment's plans.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.sim import env as env_lib
from broncho_jax.sim import kinematics, planner, render
from broncho_jax.sim import oracle as oracle_lib
from broncho_jax.sim.appearance import virtual_appearance

# Views render, and planned actions are computed, in calls of exactly CHUNK poses: one compile of each for every
# plan length and number of views (a shape per plan cost a renderer compile per plan: minutes on a loaded CPU).
CHUNK = 256
_ROUTES: dict[tuple, tuple] = {}   # (id(plan), off_route) -> (plan, route)


@functools.partial(jax.jit, static_argnums=(5,))
def _planned_actions(path, carries, positions, rotations, subgoal_s, ocfg, scene):
  """The path-following rule's action at every (virtual) pose: (P,) int32."""
  out, _ = jax.vmap(oracle_lib.expert_decision, in_axes=(None, 0, 0, 0, 0, None, None))(
      path, carries, positions, rotations, subgoal_s, ocfg, scene)
  return out.action


def _chunks(n: int):
  """Slices of CHUNK over n items; the last is padded by the caller, so every call has the same shape."""
  return [slice(a, min(a + CHUNK, n)) for a in range(0, n, CHUNK)]


def _pad(x: np.ndarray) -> np.ndarray:
  return np.concatenate([x, np.repeat(x[-1:], CHUNK - len(x), 0)]) if len(x) < CHUNK else x


def off_route_poses(scene, positions, rotations, off_route, spec) -> tuple[np.ndarray, np.ndarray]:
  """(N, V, 3) positions and (N, V, 3, 3) rotations: each node's pose, then that pose after each bend sequence
  of `off_route` (the robot's own kinematics, sim/kinematics.py, from a straight articulation)."""
  n = len(positions)
  pos_v, rot_v = [np.asarray(positions)], [np.asarray(rotations)]
  for seq in off_route:
    state = kinematics.ScopeState(jnp.asarray(positions, jnp.float32), jnp.asarray(rotations, jnp.float32),
                                  jnp.zeros((n, 2), jnp.float32), jnp.zeros(n, jnp.int32))
    for a in seq:
      state, _ = kinematics.step_scopes(scene, state, jnp.full(n, int(a), jnp.int32), spec)
    pos_v.append(np.asarray(state.position))
    rot_v.append(np.asarray(state.rotation))
  return np.stack(pos_v, 1), np.stack(rot_v, 1)


def dense_route(env: env_lib.BatchedEnv, plan: planner.Plan, off_route: tuple = ()
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(views (N, V, H, W, 3) uint8, planned actions (N, V), subgoal nodes (J,)) of a plan's planning flight,
  V = 1 + len(off_route) (module docstring). View 0's action is the flight's own."""
  off_route = tuple(tuple(int(a) for a in seq) for seq in off_route)
  key = (id(plan), off_route)
  if key in _ROUTES and _ROUTES[key][0] is plan:
    return _ROUTES[key][1]
  scene, cfg = env.single.scene, env.cfg
  pos, rot, acts = planner.planning_flight(scene, plan, cfg.scope, cfg.oracle, cfg.plan.max_flight_steps)
  n = len(pos)
  # Subgoals are poses of this same flight (make_plan), so each matches one node exactly.
  dist = (np.linalg.norm(pos[None] - plan.subgoal_positions[:, None], axis=-1)
          + np.linalg.norm((rot[None] - plan.subgoal_rotations[:, None]).reshape(plan.num_subgoals, n, 9), axis=-1))
  subgoal_nodes = np.argmin(dist, axis=1)
  pos_v, rot_v = off_route_poses(scene, pos, rot, off_route, cfg.scope)
  v = pos_v.shape[1]
  keys = jax.random.split(jax.random.key(0), n * v)   # the virtual style draws no noise
  views = render.render_chunked(scene, pos_v.reshape(n * v, 3), rot_v.reshape(n * v, 3, 3), virtual_appearance(),
                                keys, chunk=CHUNK, cfg=cfg.render, style="virtual")
  views = views.reshape((n, v) + views.shape[1:])
  actions = np.repeat(np.asarray(acts, np.int64)[:, None], v, 1)
  if v > 1:
    # The subgoal a node flies toward: the first keyframe at or after it.
    active = np.minimum(np.searchsorted(np.sort(subgoal_nodes), np.arange(n)), plan.num_subgoals - 1)
    flat_pos, flat_rot = pos_v[:, 1:].reshape(-1, 3), rot_v[:, 1:].reshape(-1, 3, 3)
    sub_s = np.repeat(np.asarray(plan.subgoal_s, np.float32)[active], v - 1)
    off = []
    for sl in _chunks(len(flat_pos)):
      p = jnp.asarray(_pad(flat_pos[sl]), jnp.float32)
      carries = jax.vmap(oracle_lib.initial_carry, in_axes=(None, 0))(plan.path, p)
      a = _planned_actions(plan.path, carries, p, jnp.asarray(_pad(flat_rot[sl]), jnp.float32),
                           jnp.asarray(_pad(sub_s[sl])), cfg.oracle, scene)
      off.append(np.asarray(a, np.int64)[: sl.stop - sl.start])
    actions[:, 1:] = np.concatenate(off).reshape(n, v - 1)
  route = (views, actions, subgoal_nodes)
  _ROUTES[key] = (plan, route)
  return route
