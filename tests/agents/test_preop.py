"""Preop guidance voting and the trigger rules, on hand-worked sequences and against statistics.multimode."""
import statistics

import numpy as np
import pytest

from broncho_jax.actions import Action
from broncho_jax.agents.preop import FORWARD_BIAS, STAGNATION, PreopGuidance, TriggerMonitor

F, B, L, R, U, D, S = (int(a) for a in Action)


def test_vote_uses_each_subgoals_prior_and_the_last_ten_cycles():
  # priors[j] is the transition into subgoal j; 11 cycles: the first (subgoal 0 -> Forward) falls out.
  guide = PreopGuidance([F, L, L, U, F], window=10)
  for j in [0, 0, 1, 1, 1, 2, 3, 3, 4, 4, 4]:
    guide.observe(j)
  assert guide.buffer == (F, L, L, L, L, U, U, F, F, F)
  # Forward 4, Left 4, Up 2: the tie goes to the action seen most recently (Forward).
  assert guide.query() == F
  guide.observe(1)  # one more Left pushes the oldest Forward out: Left 5, Forward 3
  assert guide.buffer == (L, L, L, L, U, U, F, F, F, L)
  assert guide.query() == L


def test_vote_without_tie_and_short_buffer():
  guide = PreopGuidance([R, D, F])
  for j in [0, 1, 1]:
    guide.observe(j)
  assert guide.query() == D
  guide.reset()
  guide.observe(0)
  assert guide.query() == R


def test_vote_matches_multimode_with_most_recent_tiebreak():
  rng = np.random.default_rng(0)
  priors = rng.integers(0, 6, size=12).tolist()
  guide = PreopGuidance(priors, window=10)
  for _ in range(500):
    guide.observe(int(rng.integers(0, 12)))
    buf = guide.buffer
    modes = statistics.multimode(buf)
    got = guide.query()
    assert got in modes
    last_seen = {a: max(i for i, b in enumerate(buf) if b == a) for a in modes}
    assert got == max(modes, key=last_seen.get)


def test_preop_rejects_bad_input():
  with pytest.raises(ValueError, match="motion actions"):
    PreopGuidance([F, S])
  with pytest.raises(ValueError, match="empty"):
    PreopGuidance([])
  guide = PreopGuidance([F, L])
  with pytest.raises(ValueError, match="buffer is empty"):
    guide.query()
  with pytest.raises(ValueError, match="subgoal_index 2"):
    guide.observe(2)


def _feed(monitor, actions):
  for a in actions:
    monitor.record(a)
  return monitor.check()


def test_stagnation_after_eight_bends_only():
  assert _feed(TriggerMonitor(), [L, R, U, D, L, R, U]) is None
  assert _feed(TriggerMonitor(), [L, R, U, D, L, R, U, D]) == STAGNATION


@pytest.mark.parametrize("breaker", [F, B, S])
def test_translation_or_switch_breaks_a_bend_run(breaker):
  assert _feed(TriggerMonitor(), [L] * 5 + [breaker] + [U] * 7) is None
  assert _feed(TriggerMonitor(), [L] * 5 + [breaker] + [U] * 8) == STAGNATION


def test_no_motion_does_not_break_a_run():
  assert _feed(TriggerMonitor(), [L] * 4 + [None, None] + [R] * 4) == STAGNATION
  assert _feed(TriggerMonitor(), [F, None, F, None, F]) == FORWARD_BIAS


def test_forward_bias_after_three_forwards():
  assert _feed(TriggerMonitor(), [F, F]) is None
  assert _feed(TriggerMonitor(), [L, F, F, F]) == FORWARD_BIAS
  for breaker in (L, B, S):
    assert _feed(TriggerMonitor(), [F, F, breaker, F]) is None


def test_query_resets_runs_and_stagnation_arms_one_forward():
  m = TriggerMonitor()
  assert _feed(m, [L] * 8) == STAGNATION
  m.queried(STAGNATION)
  assert m.check() is None and m.forward_enforced
  m.consume_enforced_forward()
  assert not m.forward_enforced
  assert _feed(m, [F, F, F]) == FORWARD_BIAS
  m.queried(FORWARD_BIAS)
  assert not m.forward_enforced and m.check() is None
  assert _feed(m, [F, F]) is None  # the run restarted at the query
  assert _feed(m, [F]) == FORWARD_BIAS
  with pytest.raises(ValueError, match="unknown trigger"):
    m.queried("boredom")
  with pytest.raises(ValueError, match="outside"):
    m.record(7)


def test_custom_run_lengths():
  assert _feed(TriggerMonitor(stagnation_bends=2, forward_run=5), [L, L]) == STAGNATION
  assert _feed(TriggerMonitor(stagnation_bends=2, forward_run=5), [F] * 4) is None
