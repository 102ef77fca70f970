"""The interaction and consensus mechanism between the reactive agent and the strategic agent (paper).

A strategic proposal is executed only when it agrees with the reactive agent's ranking; what a conflict
means depends on its source:
  preop -- proposal in the reactive top-3: execute it; otherwise output None (no action): the prior comes
           from the virtual route alone and is never forced against what the camera shows;
  llm   -- first planned action in the reactive top-5: execute it; otherwise the world-model critic ranks
           the candidates (the LLM plan, and the reactive proposal repeated for the plan's length) and the
           first action of the best is executed (`rank_all=True`: every reactive top-K action, each repeated for
           the plan's length, is a candidate beside the plan, not only the top-1). Without a critic the conflict cannot be arbitrated and the
           reactive action is executed (recorded in the decision's info).
The stagnation rule's enforced forward is executed unconditionally (the paper: "enforces a forward action").
Every Decision carries its source so the log says who moved the robot.
"""
from __future__ import annotations

import dataclasses
import logging
from typing import Any, Callable, Sequence

import numpy as np

from broncho_jax.actions import NUM_ACTIONS, Action

logger = logging.getLogger(__name__)

# "dense_preop", "veto", "resync" and "commit" are hierarchy "ours" (agents/navigator.py).
SOURCES = ("reactive", "preop", "preop_rejected", "llm", "critic", "llm_rejected", "hold", "dense_preop", "veto",
           "resync", "commit")
# critic(history_frames, candidates (K, steps) int32, target_view) -> (scores (K,), best_index).
Critic = Callable[[Any, np.ndarray, Any], tuple[Sequence[float], int]]


@dataclasses.dataclass(frozen=True)
class StrategicProposal:
  source: str                      # "preop" (one action) or "llm" (the remaining plan, first step first)
  actions: tuple[int, ...]
  info: dict = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    if self.source not in ("preop", "llm"):
      raise ValueError(f"proposal source must be 'preop' or 'llm', got {self.source!r}")
    if not self.actions or any(not 0 <= int(a) <= int(Action.DOWN) for a in self.actions):
      raise ValueError(f"proposal actions must be motion actions 0..5, got {self.actions!r}")


@dataclasses.dataclass
class Decision:
  action: int | None               # None: nothing is executed this cycle
  source: str
  info: dict = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    if self.source not in SOURCES:
      raise ValueError(f"unknown decision source {self.source!r}; expected one of {SOURCES}")


def topk_from_logits(logits) -> list[int]:
  """Actions ranked best first; equal logits keep action order (a stable sort)."""
  logits = np.asarray(logits, np.float64).reshape(-1)
  if logits.shape != (NUM_ACTIONS,) or not np.all(np.isfinite(logits)):
    raise ValueError(f"reactive logits must be {NUM_ACTIONS} finite numbers, got shape {logits.shape}")
  return [int(i) for i in np.argsort(-logits, kind="stable")]


class Consensus:
  def __init__(self, preop_topk: int = 3, llm_topk: int = 5, critic: Critic | None = None, plan_steps: int = 5,
               rank_all: bool = False):
    if not 1 <= preop_topk <= NUM_ACTIONS or not 1 <= llm_topk <= NUM_ACTIONS:
      raise ValueError(f"top-k must be in 1..{NUM_ACTIONS}, got preop_topk={preop_topk} llm_topk={llm_topk}")
    self.preop_topk, self.llm_topk, self.critic, self.plan_steps = preop_topk, llm_topk, critic, int(plan_steps)
    self.rank_all = bool(rank_all)

  def _check(self, reactive_topk, reactive_action) -> list[int]:
    ranked = [int(a) for a in reactive_topk]
    need = max(self.preop_topk, self.llm_topk)
    if len(ranked) < need or len(set(ranked)) != len(ranked) or any(not 0 <= a < NUM_ACTIONS for a in ranked):
      raise ValueError(f"reactive_topk must hold >= {need} distinct actions in 0..{NUM_ACTIONS - 1}, got {ranked}")
    if not 0 <= int(reactive_action) < NUM_ACTIONS:
      raise ValueError(f"reactive_action {reactive_action} outside 0..{NUM_ACTIONS - 1}")
    return ranked

  def decide(self, reactive_topk: Sequence[int], reactive_action: int, strategic: StrategicProposal | None = None,
             *, enforce_forward: bool = False, history_frames=None, target_view=None) -> Decision:
    ranked = self._check(reactive_topk, reactive_action)
    reactive_action = int(reactive_action)
    if enforce_forward:  # takes precedence: the stagnation rule was armed on the previous cycle
      return Decision(int(Action.FORWARD), "preop", {"rule": "enforced_forward"})
    if strategic is None:
      return Decision(reactive_action, "reactive")
    first = int(strategic.actions[0])
    if strategic.source == "preop":
      if first in ranked[: self.preop_topk]:
        return Decision(first, "preop", {"proposal": first, "rank": ranked.index(first)})
      return Decision(None, "preop_rejected", {"proposal": first, "rank": ranked.index(first)})
    if first in ranked[: self.llm_topk]:
      return Decision(first, "llm", {"proposal": list(strategic.actions), "rank": ranked.index(first)})
    info = {"proposal": list(strategic.actions), "rank": ranked.index(first)}
    if self.critic is None:
      info["fallback"] = "no critic: conflict executed as the reactive action"
      return Decision(reactive_action, "reactive", info)
    return self._arbitrate(strategic, reactive_action, history_frames, target_view, info, ranked)

  def _arbitrate(self, strategic, reactive_action, history_frames, target_view, info, ranked) -> Decision:
    plan = list(strategic.actions)[: self.plan_steps]
    plan += [plan[-1]] * (self.plan_steps - len(plan))  # fixed (K, steps) shape: a jitted critic never retraces
    # The plan's first action lies outside the reactive top-K here (else no conflict), so with rank_all every
    # top-K action differs from it and K = 1 + llm_topk is the same at every arbitration.
    rivals = [a for a in ranked[: self.llm_topk] if a != plan[0]] if self.rank_all else [reactive_action]
    candidates = np.asarray([plan] + [[a] * self.plan_steps for a in rivals], np.int32)
    info["candidates"] = candidates.tolist()
    try:
      scores, best = self.critic(history_frames, candidates, target_view)
      scores = np.asarray(scores, np.float64).reshape(-1)
      best = int(best)
      if scores.shape != (len(candidates),) or not np.all(np.isfinite(scores)) or not 0 <= best < len(candidates):
        raise ValueError(f"critic returned scores {scores.tolist()} and best {best} for {len(candidates)} candidates")
    except Exception as e:  # noqa: BLE001 - a failing critic must not stop the robot loop
      logger.warning("critic failed (%s: %s); executing the reactive action", type(e).__name__, e)
      info["fallback"] = f"critic error: {type(e).__name__}: {e}"
      return Decision(reactive_action, "reactive", info)
    info.update(scores=scores.tolist(), best=best, winner="llm" if best == 0 else "reactive")
    if best > 0 and int(candidates[best, 0]) != reactive_action:
      info["winner"] = "reactive_topk"    # another reactive candidate than its top-1
    return Decision(int(candidates[best, 0]), "critic", info)
