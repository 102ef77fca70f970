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
  assert res == {"branch_choice": 3 / 4, "branch_pairs": 2.0}
  blind = offline.branch_choice([Action.LEFT] * 4, acc[:4], [0, 0, 1, 1])   # one answer per frame
  assert blind["branch_choice"] == 2 / 4


def test_frame_groups_follow_consecutive_equal_frames():
  f = np.zeros((5, 2, 2, 3), np.uint8)
  f[2:4] = 7
  f[4] = 9
  np.testing.assert_array_equal(offline.frame_groups(f), [0, 0, 1, 1, 2])
