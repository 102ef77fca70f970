import numpy as np

from broncho_jax.actions import Action
from broncho_jax.eval import closed_loop, policies
from broncho_jax.sim import planner
from broncho_jax.sim.scene import containing_segment


def test_switch_spam_ends_trials_without_success(small_tree):
  res = closed_loop.run_trials(small_tree, ["RB1", "LB10"], lambda o, g, a: np.full(len(o), Action.SWITCH),
                               max_steps=200)
  assert all(not r.success and not r.wrong_branch for r in res)
  # One switch per subgoal and nothing else.
  assert [r.actions for r in res] == [len(r.action_log) for r in res]
  assert all((r.action_log == Action.SWITCH).all() for r in res)
  s = closed_loop.summarize(res)
  assert s["trials"] == 2 and s["success"] == 0 and s["mean_generation"] == 0.0


class _Watched:
  """A policy that notes the tip's position before each of its decisions (and the environment, to read the
  last one after the trial)."""

  def __init__(self, policy):
    self.policy, self.positions = policy, []

  def bind(self, env):
    self.env = env

  def __call__(self, o, g, a):
    self.positions.append(np.asarray(self.env.states.position)[0])
    return self.policy(o, g, a)


def test_random_policy_runs_and_keeps_frames(small_tree):
  watched = _Watched(policies.random_policy(0))
  res = closed_loop.run_trials(small_tree, ["RB4"], watched, max_steps=25, keep_frames=True)
  (r,) = res
  assert r.actions <= 25 and r.frames.shape[0] == r.actions + 1
  assert r.frames.dtype == np.uint8 and r.frames.shape[1:] == (64, 85, 3)
  assert r.terminal_generation >= 3
  # Its max generation is the deepest on-route generation among the poses it flew through (planner's rule).
  env = watched.env
  route = env.plans[0].route
  gens = [planner.route_generation(small_tree, route, min(int(containing_segment(env.single.scene, p)),
                                                          len(small_tree) - 1))
          for p in watched.positions + [np.asarray(env.states.position)[0]]]
  assert r.max_generation == max([0] + [g for g in gens if g is not None])


def test_held_rows_do_not_move_and_do_not_count(small_tree):
  """A policy that holds every other cycle: held cycles move nothing and are not actions."""
  calls = {"n": 0}

  def policy(o, g, a):
    calls["n"] += 1
    return np.full(len(o), Action.FORWARD), np.full(len(o), calls["n"] % 2 == 0)

  (r,) = closed_loop.run_trials(small_tree, ["RB4"], policy, max_steps=10, keep_frames=True)
  assert r.actions == 5 and len(r.action_log) == 5
  start = closed_loop.env_lib.BatchedEnv(small_tree).reset(["RB4"])["position"][0]
  moved = np.linalg.norm(r.endpoint - start)
  assert 5 * 2.0 - 1.0 < moved <= 5 * 2.0 + 1e-3  # five 2 mm forwards, not ten


def test_oracle_policy_reaches_its_target(small_tree):
  (r,) = closed_loop.run_trials(small_tree, ["RB4"], policies.oracle_policy(), max_steps=300)
  assert r.success and not r.wrong_branch and r.max_generation == r.terminal_generation


def test_hierarchical_controller_logs_sources_and_holds_for_the_llm(small_tree):
  from broncho_jax.eval import hierarchy
  plan = closed_loop.env_lib.BronchoEnv(small_tree).plan_for("RB4")
  terminal = small_tree.branches[plan.terminal_branch].generation
  first_gen1 = int(np.argmax(plan.subgoal_generation >= 1))
  calls = {"n": 0}

  def logits(o, g):  # switch until the first generation-1 subgoal, then forward first
    calls["n"] += 1
    row = [5.0, 0.0, 1.0, 1.0, 1.0, 1.0, 2.0] if calls["n"] > first_gen1 else [2.0, 0.0, 1.0, 1.0, 1.0, 1.0, 5.0]
    return np.tile(np.array(row), (len(o), 1))

  # Decision generation 1: the LLM is asked as soon as a generation-1 subgoal is active.
  ctl = hierarchy.HierarchicalController(logits, llm_error_rate=0.0, llm_trigger_offset=terminal - 1)
  (r,) = closed_loop.run_trials(small_tree, ["RB4"], ctl, max_steps=first_gen1 + 12)
  ex = r.extras
  assert ex["llm_calls"] == 1 and ex["sources"].get("hold", 0) == 1  # held while the LLM answered
  assert ex["llm_wait_s"] > 0 and ex["compute_s"] > 0
  # Three forwards in a row trigger preop's forward-bias query.
  assert ex["triggers"].get("forward_bias", 0) >= 1
  moved = ("reactive", "preop", "llm", "critic")
  assert r.actions == sum(n for s, n in ex["sources"].items() if s in moved)


def test_flight_report_scores_each_step_against_the_expert(small_tree):
  from broncho_jax.eval import flight_report
  always = lambda a: (lambda obs, goal: np.eye(7)[np.full(len(obs), a)])   # noqa: E731
  fwd = flight_report.fly_policy(small_tree, ["RB1", "LB10"], always(Action.FORWARD), max_steps=12)
  steps = fwd["steps"]
  assert steps["actions"][Action.FORWARD] == steps["steps"] and steps["switch_taken"] == 0
  assert 0.0 < steps["in_expert_set"] <= 1.0 and len(fwd["trials"]) == 2
  spam = flight_report.fly_policy(small_tree, ["RB1"], always(Action.SWITCH), max_steps=5)["steps"]
  # Switching from the start pose, far from every subgoal: each switch is early, none was due.
  assert spam["switch_taken"] == spam["steps"] == spam["switch_taken_early"] and spam["switch_due"] == 0
