import numpy as np

from broncho_jax.actions import Action
from broncho_jax.eval import closed_loop, policies


def test_switch_spam_ends_trials_without_success(small_tree):
  res = closed_loop.run_trials(small_tree, ["RB1", "LB10"], lambda o, g, a: np.full(len(o), Action.SWITCH),
                               max_steps=200)
  assert all(not r.success and not r.wrong_branch for r in res)
  # One switch per subgoal and nothing else.
  assert [r.actions for r in res] == [len(r.action_log) for r in res]
  assert all((r.action_log == Action.SWITCH).all() for r in res)
  s = closed_loop.summarize(res)
  assert s["trials"] == 2 and s["success"] == 0 and s["mean_generation"] == 0.0


def test_random_policy_runs_and_keeps_frames(small_tree):
  res = closed_loop.run_trials(small_tree, ["RB4"], policies.random_policy(0), max_steps=25, keep_frames=True)
  (r,) = res
  assert r.actions <= 25 and r.frames.shape[0] == r.actions + 1
  assert r.frames.dtype == np.uint8 and r.frames.shape[1:] == (64, 85, 3)
  assert r.max_generation >= 0 and r.terminal_generation >= 3
