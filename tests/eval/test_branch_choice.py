"""branch_choice (metrics.offline): the metric by hand and the grouping of contrast pairs by their frame."""
import numpy as np

from broncho_jax.actions import NUM_ACTIONS, Action
from broncho_jax.metrics import offline


def _acc(*sets):
  out = np.zeros((len(sets), NUM_ACTIONS), bool)
  for i, s in enumerate(sets):
    out[i, list(s)] = True
  return out


def test_branch_choice_by_hand():
  # Two pairs (groups 0, 1) and a lone record (group 2, skipped). Pair 0: left vs right, both answered right.
  # Pair 1: {forward, left} vs {forward, right}: a forward is acceptable to both and so says nothing.
  acc = _acc({Action.LEFT}, {Action.RIGHT}, {Action.FORWARD, Action.LEFT}, {Action.FORWARD, Action.RIGHT},
             {Action.UP})
  pred = [Action.LEFT, Action.RIGHT, Action.FORWARD, Action.RIGHT, Action.UP]
  res = offline.branch_choice(pred, acc, [0, 0, 1, 1, 2])
  assert res == {"branch_choice": 3 / 4, "branch_choice_all": 3 / 4, "branch_testable": 1.0, "branch_pairs": 2.0}
  blind = offline.branch_choice([Action.LEFT] * 4, acc[:4], [0, 0, 1, 1])   # one answer per frame
  assert blind["branch_choice"] == 2 / 4


def test_records_no_action_can_tell_apart_are_not_tests_of_goal_use():
  # Pair 0 as above. Pair 1: both children up-left of the frame, labelled left and up, each accepting both:
  # whatever the policy answers is acceptable to both goals, so neither record can be right.
  acc = _acc({Action.LEFT}, {Action.RIGHT}, {Action.LEFT, Action.UP}, {Action.LEFT, Action.UP})
  res = offline.branch_choice([Action.LEFT, Action.RIGHT, Action.LEFT, Action.UP], acc, [0, 0, 1, 1])
  assert res == {"branch_choice": 1.0, "branch_choice_all": 2 / 4, "branch_testable": 2 / 4, "branch_pairs": 2.0}
  # A three-child split: an action the other two children both accept does not count for the first.
  acc3 = _acc({Action.LEFT, Action.UP}, {Action.UP}, {Action.RIGHT})
  res3 = offline.branch_choice([Action.UP, Action.UP, Action.RIGHT], acc3, [0, 0, 0])
  assert res3 == {"branch_choice": 1 / 2, "branch_choice_all": 1 / 3, "branch_testable": 2 / 3, "branch_pairs": 1.0}


def test_frame_groups_follow_consecutive_equal_frames():
  f = np.zeros((5, 2, 2, 3), np.uint8)
  f[2:4] = 7
  f[4] = 9
  np.testing.assert_array_equal(offline.frame_groups(f), [0, 0, 1, 1, 2])
