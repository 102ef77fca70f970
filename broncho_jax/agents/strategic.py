"""The long-term strategic agent: preop guidance + LLM guidance + triggers, through the consensus, per cycle.

One `step(ctx)` per control cycle, in this order (the first that applies decides the cycle):
  1. an LLM plan is being followed: its next step goes through the consensus (top-5 / critic); a step the
     consensus executes is consumed; a plan that loses (critic picks the reactive proposal, or there is no
     critic to arbitrate) is dropped, since its later steps assumed the first one;
  2. the LLM trigger fires (penultimate bifurcation): query; the robot holds while it runs (source "hold",
     no motion). Blocking (default): the call runs inside this step and the plan starts next cycle on a
     fresh frame. `llm_async=True`: the call runs on a worker thread and every cycle returns "hold" until it
     is answered, so the runtime keeps its heartbeats and frame checks alive through a 40 s call; the
     answering cycle goes straight to step 1. A rejected or failed answer is "llm_rejected", no motion;
  3. an enforced forward is armed (stagnation on the previous query): execute it;
  4. a preop trigger fires (stagnation / forward bias): majority-vote prior through the consensus (top-3);
  5. otherwise the reactive action.
The preop buffer is fed every cycle; the trigger monitor is fed the action this step returns: the runtime
must execute it as returned, and `None` must move nothing (it is the paper's "no action", not "let the
reactive agent act"). Every decision is appended to `log` with its source and latency.
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import logging
import time

import numpy as np

from broncho_jax.agents import consensus as consensus_lib
from broncho_jax.agents import llm as llm_lib
from broncho_jax.agents import preop as preop_lib

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class CycleContext:
  """What one control cycle knows. Frames are RGB uint8; only the LLM and the critic look at them."""
  logits: np.ndarray                       # (7,) reactive logits (only their ranking matters)
  subgoal_index: int
  step: int = 0
  target: str = ""
  num_subgoals: int = 0
  subgoal_generation: int = 0              # generation of the current subgoal (from the plan; 0: unknown)
  terminal_generation: int = 0             # generation of the target segment (0: unknown, LLM never asked)
  reactive_action: int | None = None       # default: the top-ranked logit
  observation: np.ndarray | None = None    # (H, W, 3) live frame, for the LLM
  arrow_view: np.ndarray | None = None     # (H, W, 3) virtual target with the red arrow, for the LLM
  target_view: np.ndarray | None = None    # (H, W, 3) virtual target, for the critic
  history_frames: np.ndarray | None = None  # (h+1, H, W, 3) recent live frames, for the critic

  @classmethod
  def coerce(cls, ctx) -> CycleContext:
    """A CycleContext from any object with the same attribute names; the runtime's DecisionContext's
    `frame` and `goal` stand for `observation` and `target_view`."""
    if isinstance(ctx, cls):
      return ctx
    get = lambda name, default=None: getattr(ctx, name, default)  # noqa: E731
    return cls(logits=np.asarray(get("logits")), subgoal_index=int(get("subgoal_index")),
               step=int(get("step", 0)), target=str(get("target", "") or ""),
               num_subgoals=int(get("num_subgoals", 0)), subgoal_generation=int(get("subgoal_generation", 0)),
               terminal_generation=int(get("terminal_generation", 0)), reactive_action=get("reactive_action"),
               observation=get("observation", get("frame")), arrow_view=get("arrow_view"),
               target_view=get("target_view", get("goal")), history_frames=get("history_frames"))


class StrategicAgent:
  def __init__(self, preop: preop_lib.PreopGuidance | None = None, llm: llm_lib.LLMGuidance | None = None,
               consensus: consensus_lib.Consensus | None = None,
               monitor: preop_lib.TriggerMonitor | None = None, recent_actions: int = 10,
               llm_async: bool = False):
    self.preop, self.llm = preop, llm
    self.consensus = consensus or consensus_lib.Consensus()
    self.monitor = monitor or preop_lib.TriggerMonitor()
    self.llm_async = llm_async
    self._executor: concurrent.futures.ThreadPoolExecutor | None = None
    self._pending: concurrent.futures.Future | None = None
    self._recent: collections.deque[int] = collections.deque(maxlen=recent_actions)
    self._plan: list[int] = []
    self.log: list[dict] = []

  def reset(self, priors=None) -> None:
    """Starts a trial; `priors` replaces the preop route (a new plan). A query in flight is abandoned."""
    if priors is not None:
      self.preop = preop_lib.PreopGuidance(priors, self.preop.window if self.preop else 10)
    elif self.preop is not None:
      self.preop.reset()
    if self.llm is not None:
      self.llm.reset()
    self.monitor.reset()
    self._recent.clear()
    self._pending, self._plan, self.log = None, [], []

  def close(self) -> None:
    if self._executor is not None:
      self._executor.shutdown(wait=False, cancel_futures=True)
      self._executor = None

  @property
  def pending_plan(self) -> tuple[int, ...]:
    return tuple(self._plan)

  def step(self, ctx) -> consensus_lib.Decision:
    ctx = CycleContext.coerce(ctx)
    start = time.perf_counter()
    ranked = consensus_lib.topk_from_logits(ctx.logits)
    reactive = ranked[0] if ctx.reactive_action is None else int(ctx.reactive_action)
    if self.preop is not None:
      self.preop.observe(ctx.subgoal_index)

    def decide(proposal=None, **kw):
      return self.consensus.decide(ranked, reactive, proposal, history_frames=ctx.history_frames,
                                   target_view=ctx.target_view, **kw)

    decision, trigger, latency = None, None, None
    if self._pending is not None:           # an asynchronous query: hold until it is answered
      decision, latency = self._collect()
    if decision is not None:
      pass
    elif self._plan:
      decision = decide(consensus_lib.StrategicProposal("llm", tuple(self._plan)))
      followed = decision.source == "llm" or decision.info.get("winner") == "llm"
      self._plan = self._plan[1:] if followed else []
      if not followed:
        logger.info("LLM plan dropped at step %d: %s", ctx.step,
                    decision.info.get("fallback", "the critic chose the reactive proposal"))
    elif self.llm is not None and self.llm.should_query(self._navigation(ctx)):
      decision, latency = self._start_query(ctx)
    elif self.monitor.forward_enforced:
      decision = decide(enforce_forward=True)
      self.monitor.consume_enforced_forward()
    elif self.preop is not None and (trigger := self.monitor.check()) is not None:
      t0 = time.perf_counter()
      proposal = self.preop.query()
      latency = time.perf_counter() - t0
      decision = decide(consensus_lib.StrategicProposal("preop", (proposal,), {"trigger": trigger}))
      decision.info["trigger"] = trigger
      self.monitor.queried(trigger)
    else:
      decision = decide()
    self.monitor.record(decision.action)
    if decision.action is not None:
      self._recent.append(int(decision.action))
    self.log.append({
        "step": int(ctx.step), "source": decision.source, "action": decision.action, "reactive_action": reactive,
        "reactive_topk": ranked[: self.consensus.llm_topk], "trigger": trigger,
        "proposal": decision.info.get("proposal", decision.info.get("plan")), "plan_left": list(self._plan),
        "latency_s": float(latency if latency is not None else time.perf_counter() - start),
        "reason": decision.info.get("reason") or decision.info.get("fallback")})
    logger.debug("step %d: %s -> %s (reactive %d)", ctx.step, decision.source, decision.action, reactive)
    return decision

  def _navigation(self, ctx: CycleContext) -> llm_lib.NavigationContext:
    return llm_lib.NavigationContext(
        step=ctx.step, target=ctx.target, subgoal_index=ctx.subgoal_index, num_subgoals=ctx.num_subgoals,
        subgoal_generation=ctx.subgoal_generation, terminal_generation=ctx.terminal_generation,
        recent_actions=tuple(self._recent))

  def _start_query(self, ctx: CycleContext):
    if ctx.observation is None or ctx.arrow_view is None:
      raise ValueError("the LLM trigger fired but the cycle context has no observation or arrow_view")
    # Copies: camera drivers may reuse their buffers while the worker thread encodes the images.
    args = (np.array(ctx.observation), np.array(ctx.arrow_view), self._navigation(ctx))
    if not self.llm_async:
      return self._result_decision(self.llm.query(*args))
    if self._executor is None:
      self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="llm-guidance")
    # Counted here, on the control thread: a query abandoned by reset() cannot count against the next trial.
    self.llm.queries += 1
    self._pending = self._executor.submit(self.llm.query, *args, count=False)
    self._pending_since = time.monotonic()
    return consensus_lib.Decision(None, "hold", {"pending": True}), None

  def _collect(self):
    """While the asynchronous query runs: a hold. When it is answered: a rejection, or None to follow the plan."""
    if not self._pending.done():
      return consensus_lib.Decision(None, "hold", {"pending": True,
                                                   "waited_s": time.monotonic() - self._pending_since}), None
    result, self._pending = self._pending.result(), None
    decision, latency = self._result_decision(result)
    return (decision if decision.source == "llm_rejected" else None), latency

  def _result_decision(self, result: llm_lib.LLMResult):
    info = {"reason": result.reason, "attempts": result.attempts, "llm_latency_s": result.latency_s}
    if result.plan is None:
      return consensus_lib.Decision(None, "llm_rejected", info), result.latency_s
    self._plan = [int(a) for a in result.plan.actions]
    info.update(plan=list(self._plan), reasoning=result.plan.reasoning)
    return consensus_lib.Decision(None, "hold", info), result.latency_s
