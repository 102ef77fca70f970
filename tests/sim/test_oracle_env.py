import jax
import jax.numpy as jnp
import numpy as np
import pytest

from broncho_jax.actions import NUM_ACTIONS, Action, has_opposed_pair
from broncho_jax.sim import airway_gen, env as env_lib, expert_flights, oracle, planner
from broncho_jax.sim.scene import scene_from_tree

TARGETS = ("RB1", "RB4", "LB10")


@pytest.fixture(scope="module")
def flights(small_tree):
  return expert_flights.fly_expert(small_tree, TARGETS)


def test_expert_reaches_every_target_without_penetration(flights):
  s = flights.summary(env_lib.EnvConfig())
  assert s["reached"] == s["total"] == len(TARGETS)
  assert s["penetrations"] == 0
  assert all(g >= 2 for g in s["max_generation"])
  assert s["max_generation"] == s["terminal_generation"]


def test_acceptable_sets_are_well_formed_along_flights(flights):
  valid = flights.records["valid"]
  acc = flights.records["acceptable"][valid]
  act = flights.records["action"][valid]
  sizes = acc.sum(-1)
  assert sizes.min() >= 1 and sizes.max() <= 4
  assert acc[np.arange(len(act)), act].all(), "the expert label is always acceptable"
  assert not any(has_opposed_pair(a) for a in acc)
  assert (act == Action.SWITCH).sum() == sum(p.num_subgoals for p in flights.plans)


def test_acceptable_sets_under_random_perturbations(flights):
  """Poses jittered off the expert flight (rotated, shifted) still give 1-4 actions, never opposed."""
  plan = flights.plans[1]
  rng = np.random.default_rng(0)
  outs = []
  decide = jax.jit(oracle.expert_decision, static_argnums=5)
  for j in range(plan.num_subgoals):
    for _ in range(4):
      pos = plan.subgoal_positions[j] + rng.normal(0, 0.7, 3).astype(np.float32)
      ang = rng.normal(0, 15, 3)
      from broncho_jax.sim import pose
      rot = (plan.subgoal_rotations[j] @ pose.rot_x(ang[0]) @ pose.rot_y(ang[1]) @ pose.rot_z(ang[2]))
      carry = oracle.initial_carry(plan.path, jnp.asarray(pos))
      out, _ = decide(plan.path, carry, pos, rot.astype(np.float32), jnp.float32(plan.subgoal_s[j]),
                      oracle.OracleConfig())
      outs.append(np.asarray(out.acceptable))
  outs = np.stack(outs)
  assert outs.shape[1] == NUM_ACTIONS
  assert outs.sum(-1).min() >= 1 and outs.sum(-1).max() <= 4
  assert not any(has_opposed_pair(a) for a in outs)


def test_switch_acceptable_exactly_at_a_subgoal(flights):
  plan = flights.plans[0]
  j = plan.num_subgoals // 2
  carry = oracle.initial_carry(plan.path, jnp.asarray(plan.subgoal_positions[j]))
  out, _ = oracle.expert_decision(plan.path, carry, plan.subgoal_positions[j], plan.subgoal_rotations[j],
                                  jnp.float32(plan.subgoal_s[j]))
  assert bool(out.acceptable[Action.SWITCH]) and int(out.action) == Action.SWITCH


def test_subgoals_are_visually_distinct_keyframes(small_tree, flights):
  """Consecutive subgoal views differ (scikit-image SSIM below the keyframe threshold), unlike even spacing."""
  from skimage.metrics import structural_similarity
  env = env_lib.BronchoEnv(small_tree)
  cfg = planner.PlanConfig()
  for p in flights.plans:
    views = env.subgoal_views(p.target).astype(np.float64) / 255.0
    sims = [structural_similarity(a, b, channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                  use_sample_covariance=False) for a, b in zip(views[:-2], views[1:-1])]
    assert max(sims) < cfg.keyframe_ssim + 0.02, (p.target, np.round(sims, 3))  # the final pose is exempt
    assert np.diff(p.subgoal_s[:-1]).min() >= cfg.subgoal_spacing_mm - 1e-3   # the final pose ends any list
  # Evenly spaced subgoals along the same flight include near-identical trachea views.
  even = planner.make_plan(small_tree, env.scene, "RB1", flights.plans[0].terminal_branch,
                           planner.PlanConfig(keyframe_ssim=0.0))
  assert even.num_subgoals > flights.plans[0].num_subgoals
  ev = env_lib.BronchoEnv(small_tree, env_lib.EnvConfig(plan=planner.PlanConfig(keyframe_ssim=0.0)))
  views = ev.subgoal_views("RB1").astype(np.float64) / 255.0
  assert structural_similarity(views[0], views[1], channel_axis=-1, data_range=1.0, gaussian_weights=True,
                               sigma=1.5, use_sample_covariance=False) > 0.9


def test_routes_part_at_a_subgoal_still_in_the_parent_branch():
  """Where two routes part, each plan's first subgoal of its own shows the turn into its branch from the parent
  (a pose after the turn, before the entrance), not a view from inside the branch. Version-2 keyframes (only
  poses between two forward steps) skipped that pose for the held-out phantom's left lung."""
  tree = airway_gen.heldout_phantom()
  env = env_lib.BronchoEnv(tree)
  for cfg, all_parent in ((planner.PlanConfig(), True), (planner.PlanConfig(keyframe_after_bend=False), False)):
    plans = [planner.make_plan(tree, env.scene, t, b, cfg) for t, b in
             airway_gen.plan_target_branches(tree, ("RB1", "LB1+2")).items()]
    right, left = plans
    n = min(right.num_subgoals, left.num_subgoals)
    split = int(np.argmax(np.linalg.norm(right.subgoal_positions[:n] - left.subgoal_positions[:n], axis=1) > 0.5))
    firsts = (right.subgoal_generation[split], left.subgoal_generation[split])
    assert all(g == 0 for g in firsts) == all_parent, firsts   # generation 0: the trachea


def test_preop_priors_are_motion_actions(flights):
  for p in flights.plans:
    assert p.preop_actions.shape == (p.num_subgoals,)
    assert set(np.unique(p.preop_actions)) <= {int(a) for a in Action if a != Action.SWITCH}
    assert p.preop_actions[0] == Action.FORWARD  # the first keyframe lies straight down the trachea
    # Keyframes sit where the view changes, mostly across turns: the priors mix forwards and bends.
    assert 0.15 < (p.preop_actions == Action.FORWARD).mean() < 0.9


def test_env_reset_step_and_agreement_with_batched_rollout(small_tree, flights):
  env = env_lib.BronchoEnv(small_tree)
  obs = env.reset("RB4", seed=0)
  assert obs["image"].shape == (64, 85, 3) and obs["image"].dtype == np.uint8
  assert obs["goal"].shape == (64, 85, 3) and obs["subgoal_index"] == 0
  assert obs["quaternion"].shape == (4,) and obs["generation"] == 0
  # Fly the single-scope env with its own expert: it must retrace the batched rollout step for step.
  i = TARGETS.index("RB4")
  expected = flights.records["position"][i][flights.records["valid"][i]]
  positions, info = [np.asarray(env.state.position)], {"done": False}
  while not info["done"]:
    out = env.expert()
    obs, info = env.step(int(out.action))
    positions.append(np.asarray(env.state.position))
  assert info["reached"]
  np.testing.assert_allclose(np.stack(positions[:-1]), expected, atol=1e-4)
  with pytest.raises(RuntimeError, match="episode is over"):
    env.step(Action.FORWARD)


def test_env_rejects_unknown_actions(small_tree):
  env = env_lib.BronchoEnv(small_tree)
  env.reset("RB1")
  for bad in (7, -1, "sideways", 2.5):
    with pytest.raises(ValueError, match="unknown action"):
      env.step(bad)


def test_batched_env_matches_single_env(small_tree):
  batched = env_lib.BatchedEnv(small_tree)
  obs = batched.reset(["RB1", "LB10"])
  assert obs["image"].shape == (2, 64, 85, 3) and obs["goal"].shape == (2, 64, 85, 3)
  single = env_lib.BronchoEnv(small_tree)
  single.reset("LB10")
  actions = [Action.FORWARD, Action.LEFT, Action.FORWARD, Action.UP, Action.SWITCH, Action.FORWARD]
  for a in actions:
    obs, info = batched.step([Action.FORWARD, a])
    single.step(a)
  np.testing.assert_allclose(obs["position"][1], np.asarray(single.state.position), atol=1e-5)
  assert obs["subgoal_index"][1] == single.subgoal == 1 and obs["subgoal_index"][0] == 0
  with pytest.raises(ValueError, match="actions must be"):
    batched.step([0, 9])


def test_arrow_prompt_marks_the_route_in_red(flights, small_tree):
  from broncho_jax.sim.camera import scaled_camera
  env = env_lib.BronchoEnv(small_tree)
  plan = flights.plans[2]
  views = env.subgoal_views(plan.target)
  j = plan.num_subgoals // 2
  prompt = planner.arrow_prompt(views[j], plan, j, scaled_camera())
  assert prompt.shape == views[j].shape and prompt.dtype == np.uint8
  red = (prompt[..., 0] > 200) & (prompt[..., 1] < 60) & (prompt[..., 2] < 60)
  assert red.sum() > 10 and not ((views[j][..., 0] > 200) & (views[j][..., 1] < 60)).any()
  big = planner.arrow_prompt(np.repeat(np.repeat(views[j], 4, 0), 4, 1), plan, j, scaled_camera())
  assert big.shape == (256, 340, 3)


def test_missed_switches_leave_overshoot_states_labelled_switch(small_tree):
  f = expert_flights.fly_expert(small_tree, ("RB4",), miss_switch=0.5, seed=1)
  valid = f.records["valid"][0]
  label, executed = f.records["action"][0][valid], f.records["executed"][0][valid]
  missed = (label == Action.SWITCH) & (executed == Action.FORWARD)
  assert missed.any()
  # After a missed switch the expert still asks for the switch (it is due, and now overdue).
  i = int(np.flatnonzero(missed)[0])
  assert label[i + 1] == Action.SWITCH
  assert f.summary(env_lib.EnvConfig())["reached"] == 1


def test_a_worlds_env_flies_its_plans_without_planning_again(small_tree, monkeypatch):
  # generate.world plans on the scene padded to SCENE_ROWS; an env plans on its own unpadded scene. The plans
  # must agree exactly for a world's env to fly the world's plans instead of making them a second time.
  from data_pipeline import generate
  padded = scene_from_tree(small_tree, bucket=generate.SCENE_ROWS)
  branches = airway_gen.plan_target_branches(small_tree, ("LB10",))
  plans = {t: planner.make_plan(small_tree, padded, t, branches[t]) for t in branches}
  own = env_lib.BronchoEnv(small_tree)
  for t, p in plans.items():
    q = own.plan_for(t)
    for field in ("subgoal_positions", "subgoal_rotations", "subgoal_s", "preop_actions"):
      np.testing.assert_array_equal(getattr(p, field), getattr(q, field), err_msg=f"{t}: {field}")
  w = generate.World(small_tree, padded, plans, np.asarray(small_tree.root.end, np.float32))

  def no_planning(*a, **k):
    raise AssertionError("the env planned a target the world had planned")

  monkeypatch.setattr(planner, "make_plan", no_planning)
  env = w.batched_env()
  env.reset(["LB10"])
  assert env.plans[0] is plans["LB10"]
