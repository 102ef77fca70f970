"""Controllable reactive agents: the expert's decision, made wrong at a set rate and kind, as logits."""
import numpy as np
import pytest

from broncho_jax.actions import Action
from broncho_jax.agents.consensus import topk_from_logits
from broncho_jax.eval import closed_loop, controllable, policies
from broncho_jax.sim import env as env_lib

F, B, L, R, U, D, S = (int(a) for a in Action)


def test_ranking_puts_the_label_at_its_rank_then_the_other_acceptable_actions():
  rng = np.random.default_rng(0)
  acc = np.zeros(7, bool)
  acc[[F, R]] = True
  order = controllable.ranking(B, R, acc, 2, rng)
  assert order[:3] == [B, R, F] and sorted(order) == list(range(7))
  assert controllable.ranking(B, R, acc, 4, rng)[3] == R
  clean = controllable.ranking(R, R, acc, 2, rng)
  assert clean[:2] == [R, F]
  assert topk_from_logits(controllable.ranked_logits(order)) == order


class _Recorder:
  """Flies the expert (its own, independent oracle) and records the agent's logits beside its label."""

  def __init__(self, agent):
    self.agent, self.oracle, self.rows = agent, policies.oracle_policy(), []

  def bind(self, env):
    self.env = env
    self.agent.bind(env)
    self.oracle.bind(env)

  def __call__(self, obs, goal, active):
    logits = self.agent(obs, goal)
    out = np.full(len(active), S)
    for i in np.flatnonzero(active):
      dec = self.oracle.decision(i)
      label, acc = int(dec.action), np.asarray(dec.acceptable, bool)
      self.rows.append((topk_from_logits(logits[i]), label, acc, self.agent.probe.near_split(i, 6.0)))
      out[i] = label          # the expert flies, so every cycle sees the expert's own states
    return out


def fly(tree, kind, rate, seed=0, steps=90):
  rec = _Recorder(controllable.ControllableReactive(kind, rate, seed=seed))
  closed_loop.run_trials(tree, ["RB4"], rec, max_steps=steps)
  return rec


def test_rate_zero_is_the_expert(small_tree):
  rows = fly(small_tree, "random", 0.0).rows
  assert rows and all(order[0] == label for order, label, _, _ in rows)


def test_random_errors_are_wrong_with_the_label_second_and_seeded(small_tree):
  rows = fly(small_tree, "random", 1.0).rows
  assert all(not acc[order[0]] and order[1] == label for order, label, acc, _ in rows)
  again = fly(small_tree, "random", 1.0).rows
  other = fly(small_tree, "random", 1.0, seed=1).rows
  assert [r[0] for r in again] == [r[0] for r in rows]
  assert [r[0] for r in other] != [r[0] for r in rows]
  half = fly(small_tree, "random", 0.4).rows
  wrong = np.mean([order[0] != label for order, label, _, _ in half])
  assert 0.2 < wrong < 0.6


def test_mirrored_swaps_left_and_right_only_near_a_split(small_tree):
  rows = fly(small_tree, "mirrored", 1.0, steps=150).rows
  swap = {L: R, R: L}
  lateral_near = [(o, lab) for o, lab, _, near in rows if near and lab in swap]
  assert lateral_near and all(o[0] == swap[lab] and o[1] == lab for o, lab in lateral_near)
  assert all(o[0] == lab for o, lab, _, near in rows if not (near and lab in swap))


def test_near_split_matches_the_routes_branch_changes(small_tree):
  env = env_lib.BatchedEnv(small_tree)
  env.reset(["RB4"])
  probe = controllable.ExpertProbe()
  probe.bind(env)
  path = env.plans[0].path
  branch, s = np.asarray(path.branch)[: int(path.count)], np.asarray(path.s)[: int(path.count)]
  changes = [s[k] for k in range(1, len(s)) if branch[k] != branch[k - 1]]
  assert np.allclose(probe.splits[0], changes) and len(changes) == len(env.plans[0].route) - 1
  assert not probe.near_split(0, 6.0) or min(abs(c - s[int(probe.carries.progress[0])]) for c in changes) <= 6


@pytest.mark.parametrize("kind,top1", [("premature_switch", S), ("stuck_forward", F)])
def test_switch_and_forward_errors(small_tree, kind, top1):
  rows = fly(small_tree, kind, 1.0).rows
  eligible = [(o, lab) for o, lab, _, _ in rows if lab != top1]
  assert eligible and all(o[0] == top1 and o[1] == lab for o, lab in eligible)


def test_late_switch_flies_on_toward_the_next_subgoal(small_tree):
  rows = fly(small_tree, "late_switch", 1.0, steps=150).rows
  due = [o for o, lab, _, _ in rows if lab == S]
  assert due and all(o[0] != S and o[1] == S for o in due)
  with pytest.raises(ValueError, match="error kind"):
    controllable.ControllableReactive("sideways", 0.1)
