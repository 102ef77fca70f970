"""Preoperative guidance and the two failure triggers that call it (paper: "Preoperative Guidance").

The planner logs one prior action per subgoal transition (`Plan.preop_actions[j]`: the relative pose of
virtual frame j-1 -> j mapped to a motion action; j = 0 from the start pose). While the scope is heading for
subgoal j it is somewhere between virtual frames j-1 and j, so the prior that describes the motion it still
has to make is `preop_actions[j]`: every control cycle pushes that prior into a rolling buffer, and a query
returns the majority over the last `window` (10) cycles. The guidance never looks at the live frame: that
isolation is the point of the module (a failsafe when the real view is corrupted).

Triggers (paper's failure specifications), fed with every *executed* action:
  stagnation   -- 8 consecutive bends with no translation: query, then enforce one forward;
  forward_bias -- 3 consecutive forwards: query (the prior may ask for the turn the policy is missing).
Standard library and numpy only: the thin runtime imports this module.
"""
from __future__ import annotations

import collections
from typing import Sequence

from broncho_jax.actions import BEND_ACTIONS, MOTION_ACTIONS, NUM_ACTIONS, Action

STAGNATION = "stagnation"
FORWARD_BIAS = "forward_bias"


class PreopGuidance:
  """Rolling buffer of the planned route's action priors with a majority vote on query."""

  def __init__(self, priors: Sequence[int], window: int = 10):
    priors = [int(p) for p in priors]
    if not priors:
      raise ValueError("priors is empty: a plan has at least one subgoal")
    bad = [p for p in priors if p not in {int(a) for a in MOTION_ACTIONS}]
    if bad:
      raise ValueError(f"priors must be motion actions 0..5 (no switch); got {bad[:5]}")
    if window < 1:
      raise ValueError(f"window must be >= 1, got {window}")
    self.priors = tuple(priors)
    self.window = int(window)
    self._buffer: collections.deque[int] = collections.deque(maxlen=self.window)

  def reset(self) -> None:
    self._buffer.clear()

  @property
  def buffer(self) -> tuple[int, ...]:
    return tuple(self._buffer)

  def observe(self, subgoal_index: int) -> int:
    """Pushes the prior of the current subgoal (the transition into it); returns that prior."""
    j = int(subgoal_index)
    if not 0 <= j < len(self.priors):
      raise ValueError(f"subgoal_index {j} outside the plan's 0..{len(self.priors) - 1}")
    self._buffer.append(self.priors[j])
    return self.priors[j]

  def query(self) -> int:
    """Majority vote over the buffered priors. Ties go to the tied action seen most recently: the recent
    frames are the ones closest to where the scope is now."""
    if not self._buffer:
      raise ValueError("query() before any observe(): the buffer is empty")
    counts = collections.Counter(self._buffer)
    best = max(counts.values())
    for action in reversed(self._buffer):
      if counts[action] == best:
        return action
    raise AssertionError("unreachable")


class TriggerMonitor:
  """Counts runs of executed actions and says when preoperative guidance must be queried.

  Rules: a bend extends the bend run and breaks the forward run; a forward extends the forward run and breaks
  the bend run; backward (a translation) and switch break both. `None` (no motion this cycle: a hold or a
  rejected proposal) leaves both runs as they are, since nothing moved. After a query both runs restart from
  zero (`reset_counts`), and a stagnation query arms one enforced forward, read by the consensus through
  `forward_enforced` and cleared by `consume_enforced_forward` once executed.
  """

  def __init__(self, stagnation_bends: int = 8, forward_run: int = 3):
    if stagnation_bends < 1 or forward_run < 1:
      raise ValueError(f"run lengths must be >= 1, got stagnation_bends={stagnation_bends} "
                       f"forward_run={forward_run}")
    self.stagnation_bends, self.forward_run = int(stagnation_bends), int(forward_run)
    self.bend_count = 0
    self.forward_count = 0
    self.forward_enforced = False

  def reset(self) -> None:
    self.reset_counts()
    self.forward_enforced = False

  def reset_counts(self) -> None:
    self.bend_count = 0
    self.forward_count = 0

  def record(self, action: int | None) -> None:
    """Feeds one executed action (None = nothing was executed this cycle)."""
    if action is None:
      return
    a = int(action)
    if not 0 <= a < NUM_ACTIONS:
      raise ValueError(f"action {a} outside 0..{NUM_ACTIONS - 1}")
    if a in BEND_ACTIONS:
      self.bend_count += 1
      self.forward_count = 0
    elif a == Action.FORWARD:
      self.forward_count += 1
      self.bend_count = 0
    else:  # backward (a translation) or switch: both runs end
      self.reset_counts()

  def check(self) -> str | None:
    """'stagnation', 'forward_bias' or None for the cycle about to be decided (counts are not consumed:
    call `queried` once the guidance was actually asked)."""
    if self.bend_count >= self.stagnation_bends:
      return STAGNATION
    if self.forward_count >= self.forward_run:
      return FORWARD_BIAS
    return None

  def queried(self, trigger: str) -> None:
    """Marks that guidance was queried for `trigger`: runs restart; stagnation arms an enforced forward."""
    if trigger not in (STAGNATION, FORWARD_BIAS):
      raise ValueError(f"unknown trigger {trigger!r}; expected {STAGNATION!r} or {FORWARD_BIAS!r}")
    self.reset_counts()
    if trigger == STAGNATION:
      self.forward_enforced = True

  def consume_enforced_forward(self) -> None:
    self.forward_enforced = False
