"""Labels that know the wall (oracle.wall_guard): from off-centre poses in a straight and a curved stretch of
lumen, forward alone is not acceptable and the bend away from the wall is; the expert's own flight re-centres
without contact, while a forward-only pilot hits the wall and is scored wrong on the way."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from broncho_jax.actions import Action
from broncho_jax.sim import kinematics, oracle, planner
from broncho_jax.sim.scene import lumen_sdf, scene_from_tree

CFG = oracle.OracleConfig()
SPEC = kinematics.ScopeSpec()
decide = jax.jit(oracle.expert_decision, static_argnums=5)
step = jax.jit(kinematics.step_scope, static_argnums=3)


def test_the_oracle_and_the_kinematics_agree_on_where_the_wall_is():
  assert CFG.wall_clearance_mm == pytest.approx(SPEC.clearance_mm)
  assert CFG.blend_mm == SPEC.blend_mm and CFG.step_mm == SPEC.translation_mm


@pytest.fixture(scope="module")
def world(small_tree):
  scene = scene_from_tree(small_tree)
  plan = planner.make_plan(small_tree, scene, "RB1", _branch(small_tree, "RB1"))
  return scene, plan


def _branch(tree, target):
  from broncho_jax.sim import airway_gen
  return airway_gen.plan_target_branches(tree, (target,))[target]


def _frame(z):
  z = z / np.linalg.norm(z)
  x = np.cross([0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0], z)
  x /= np.linalg.norm(x)
  return np.stack([x, np.cross(z, x), z], axis=1).astype(np.float32)


def _pose_near_wall(scene, plan, i: int, outward: np.ndarray, wall_mm: float):
  """A pose at path sample i, shifted along `outward` until its wall distance is `wall_mm`, looking along the
  path's tangent (a scope that drifted sideways without turning)."""
  pts = np.asarray(plan.path.points)
  tangent = pts[i + 1] - pts[i - 1]
  rot = _frame(tangent)
  outward = outward - np.dot(outward, rot[:, 2]) * rot[:, 2]
  outward /= np.linalg.norm(outward)
  lo, hi = 0.0, 20.0
  for _ in range(40):   # bisect the offset: the wall distance falls monotonically toward the wall
    mid = 0.5 * (lo + hi)
    d = -float(lumen_sdf(scene, jnp.asarray(pts[i] + mid * outward, jnp.float32), CFG.blend_mm))
    lo, hi = (mid, hi) if d > wall_mm else (lo, mid)
  return (pts[i] + lo * outward).astype(np.float32), rot


def _straight_and_curved(plan):
  """(sample, outward direction) in the straightest and the most curved stretch of the narrower bronchi
  (radius under 4 mm: there a drift to 1.5 mm from the wall leaves the heading error under 30 deg, so the
  heading rule alone would accept forward)."""
  pts, radius = np.asarray(plan.path.points), np.asarray(plan.path.radius)
  n = int(plan.path.count)
  t = np.zeros_like(pts)
  t[1:n - 1] = pts[2:n] - pts[:n - 2]
  t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-9)
  turn = np.full(len(pts), np.nan)
  turn[3:n - 3] = np.linalg.norm(t[5:n - 1] - t[1:n - 5], axis=-1)   # change of direction around each sample
  narrow = np.isfinite(turn) & (radius < 4.0)
  straight = int(np.nanargmin(np.where(narrow, turn, np.nan)))
  curved = int(np.nanargmax(np.where(narrow, turn, np.nan)))
  # Outward of the curve: against the direction the tangent turns toward.
  bend_dir = t[curved + 2] - t[curved - 2]
  return [(straight, np.cross(t[straight], [0.3, 1.0, 0.2])), (curved, -bend_dir)]


def _wall(scene, position) -> float:
  return -float(lumen_sdf(scene, jnp.asarray(position), CFG.blend_mm))


def _fly(scene, plan, position, rotation, steps: int, pilot):
  state = kinematics.initial_state(position, rotation)
  carry = oracle.initial_carry(plan.path, jnp.asarray(position))
  goal = jnp.float32(plan.subgoal_s[-1])
  contacts, wrong = 0, 0
  for _ in range(steps):
    out, carry = decide(plan.path, carry, state.position, state.rotation, goal, CFG, scene)
    a = pilot(out)
    wrong += int(not bool(out.acceptable[a]))
    state, info = step(scene, state, jnp.int32(a), SPEC)
    contacts += int(info.contact)
  return contacts, wrong, np.asarray(state.position)


@pytest.mark.parametrize("which", ["straight", "curved"])
def test_near_the_wall_forward_is_wrong_and_the_inward_bend_is_right(world, which):
  scene, plan = world
  i, outward = _straight_and_curved(plan)[["straight", "curved"].index(which)]
  position, rotation = _pose_near_wall(scene, plan, i, outward, wall_mm=1.5)
  carry = oracle.initial_carry(plan.path, jnp.asarray(position))
  with_wall, _ = decide(plan.path, carry, position, rotation, jnp.float32(plan.subgoal_s[-1]), CFG, scene)
  without, _ = decide(plan.path, carry, position, rotation, jnp.float32(plan.subgoal_s[-1]), CFG)
  assert bool(without.acceptable[Action.FORWARD]), "the heading rule alone accepts forward along the wall"
  assert not bool(with_wall.acceptable[Action.FORWARD])
  label = Action(int(with_wall.action))
  assert label in (Action.LEFT, Action.RIGHT, Action.UP, Action.DOWN) and bool(with_wall.acceptable[label])
  # The label turns the optical axis toward the lumen: after it, a forward step ends farther from the wall.
  state, _ = step(scene, kinematics.initial_state(position, rotation), jnp.int32(label), SPEC)
  ahead = lambda st: _wall(scene, np.asarray(st.position) + SPEC.translation_mm * np.asarray(st.rotation)[:, 2])  # noqa: E731
  assert ahead(state) > ahead(kinematics.initial_state(position, rotation))


@pytest.mark.parametrize("which", ["straight", "curved"])
def test_the_expert_recentres_where_a_forward_only_pilot_scrapes_the_wall(world, which):
  scene, plan = world
  i, outward = _straight_and_curved(plan)[["straight", "curved"].index(which)]
  position, rotation = _pose_near_wall(scene, plan, i, outward, wall_mm=1.5)
  contacts, wrong, end = _fly(scene, plan, position, rotation, 16, lambda out: int(out.action))
  assert contacts == 0 and wrong == 0
  assert _wall(scene, end) > 1.5 + CFG.wall_margin_mm, "the expert's flight moved the tip toward the centre"
  f_contacts, f_wrong, _ = _fly(scene, plan, position, rotation, 12, lambda out: int(Action.FORWARD))
  assert f_wrong >= 1, "a forward-only pilot is scored wrong next to the wall"
  assert f_contacts + f_wrong >= 3
