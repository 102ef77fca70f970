import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from broncho_jax.actions import Action, BENDING_RANGE_DEG
from broncho_jax.sim import airway_gen, kinematics, planner
from broncho_jax.sim.scene import lumen_sdf, scene_from_tree

SPEC = kinematics.ScopeSpec()


@pytest.fixture(scope="module")
def world(small_tree):
  scene = scene_from_tree(small_tree)
  branch = airway_gen.plan_target_branches(small_tree, ("LB10",))["LB10"]
  path = planner.path_arrays(small_tree, branch)
  return scene, planner.start_pose(path)


@jax.jit
def _scan(scene, state, actions):
  def body(s, a):
    s2, info = kinematics.step_scope(scene, s, a, SPEC)
    return s2, (s2.position, s2.bend_deg, info.contact)

  return jax.lax.scan(body, state, actions)


def _roll(scene, pos, rot, actions):
  return _scan(scene, kinematics.initial_state(pos, rot), jnp.asarray(actions, jnp.int32))


def test_forward_moves_two_mm_and_bends_turn_nine_degrees(world):
  scene, (pos, rot) = world
  state = kinematics.initial_state(pos, rot)
  s2, info = kinematics.step_scope(scene, state, Action.FORWARD, SPEC)
  np.testing.assert_allclose(np.asarray(s2.position - state.position), 2.0 * rot[:, 2], atol=1e-5)
  assert not bool(info.contact)
  for action, axis, sign in [(Action.RIGHT, 0, 1), (Action.LEFT, 0, -1), (Action.UP, 1, -1), (Action.DOWN, 1, 1)]:
    s3, _ = kinematics.step_scope(scene, state, action, SPEC)
    fwd = np.asarray(s3.rotation)[:, 2] @ rot  # new optical axis in the old camera frame
    assert np.isclose(np.degrees(np.arccos(np.clip(fwd[2], -1, 1))), 9.0, atol=1e-3)
    assert np.sign(fwd[axis]) == sign
  s4, _ = kinematics.step_scope(scene, state, Action.SWITCH, SPEC)
  np.testing.assert_array_equal(np.asarray(s4.position), np.asarray(state.position))


def test_bend_refused_at_the_range_limit(world):
  scene, (pos, rot) = world
  state = kinematics.initial_state(pos, rot)._replace(bend_deg=jnp.asarray([126.0, 0.0], jnp.float32))
  s2, info = kinematics.step_scope(scene, state, Action.RIGHT, SPEC)
  assert bool(info.limited)
  np.testing.assert_array_equal(np.asarray(s2.rotation), np.asarray(state.rotation))
  s3, info3 = kinematics.step_scope(scene, state, Action.LEFT, SPEC)
  assert not bool(info3.limited) and float(s3.bend_deg[0]) == pytest.approx(117.0)


def test_driving_into_the_wall_is_stopped_and_counted(world):
  scene, (pos, rot) = world
  # Turn 90 degrees towards the tracheal wall, then push forward many times.
  _, (positions, _, contact) = _roll(scene, pos, rot, [Action.RIGHT] * 10 + [Action.FORWARD] * 20)
  sdf = np.asarray(jax.vmap(lambda x: lumen_sdf(scene, x))(positions))
  assert bool(np.asarray(contact).any())
  assert sdf.max() <= -SPEC.clearance_mm + 1e-3


@settings(max_examples=25, deadline=None)
@given(st.lists(st.sampled_from(list(Action)), min_size=1, max_size=80))
def test_no_action_sequence_leaves_the_lumen_or_the_bending_range(world, actions):
  scene, (pos, rot) = world
  actions = actions + [Action.SWITCH] * (80 - len(actions))  # fixed length: one compile for all examples
  _, (positions, bends, _) = _roll(scene, pos, rot, actions)
  sdf = np.asarray(jax.vmap(lambda x: lumen_sdf(scene, x))(positions))
  assert sdf.max() <= -SPEC.clearance_mm + 1e-3
  bends = np.asarray(bends)
  assert bends.min() >= BENDING_RANGE_DEG[0] - 1e-4 and bends.max() <= BENDING_RANGE_DEG[1] + 1e-4
