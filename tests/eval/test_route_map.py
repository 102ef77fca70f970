"""The route map's off-route views: poses from the robot's own bends, and the planned action from each."""
import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.actions import Action
from broncho_jax.eval import route_map
from broncho_jax.sim import env as env_lib, oracle as oracle_lib, planner

F, B, L, R, U, D, S = (int(a) for a in Action)


def _rot_y(deg):
  a = np.deg2rad(deg)
  return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_off_route_views_turn_back_toward_the_planned_line(small_tree):
  env = env_lib.BronchoEnv(small_tree)
  plan = env.plan_for("RB1")
  pos, rot, acts = planner.planning_flight(env.scene, plan, env.cfg.scope, env.cfg.oracle)
  nodes = np.arange(0, 12, 3)   # in the trachea: straight, far from the first subgoal
  seqs = ((L,), (R,), (U,), (D,), (L, L))
  pos_v, rot_v = route_map.off_route_poses(env.scene, pos[nodes], rot[nodes], seqs, env.cfg.scope)
  assert pos_v.shape == (4, 6, 3) and rot_v.shape == (4, 6, 3, 3)
  np.testing.assert_allclose(pos_v, np.repeat(pos[nodes][:, None], 6, 1), atol=1e-5)   # bends do not translate
  # One Left is 9 degrees about the camera's own y axis, negative (kinematics: Right is +).
  np.testing.assert_allclose(rot_v[:, 1], rot[nodes] @ _rot_y(-9.0), atol=1e-5)
  np.testing.assert_allclose(rot_v[:, 5], rot[nodes] @ _rot_y(-18.0), atol=1e-5)
  flat_p, flat_r = pos_v[:, 1:].reshape(-1, 3), rot_v[:, 1:].reshape(-1, 3, 3)
  carries = jax.vmap(oracle_lib.initial_carry, in_axes=(None, 0))(plan.path, jnp.asarray(flat_p))
  sub_s = jnp.full(len(flat_p), float(plan.subgoal_s[0]), jnp.float32)
  got = np.asarray(route_map._planned_actions(plan.path, carries, jnp.asarray(flat_p), jnp.asarray(flat_r), sub_s,
                                              env.cfg.oracle, env.scene)).reshape(4, 5)
  assert (acts[nodes] == F).all()          # the flight itself goes straight here
  assert (got == [R, L, D, U, R]).all(), got
