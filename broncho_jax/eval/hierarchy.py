"""The full hierarchy in the batched closed-loop harness: reactive agent + strategic agent + consensus + critic.

`HierarchicalController` is a `closed_loop.run_trials` policy. The reactive agent runs batched (one jitted
call for every scope); each scope has its own `StrategicAgent` (preop guidance on its plan's priors, LLM
guidance through a provider, the consensus with the world-model critic), which is cheap Python. The LLM is
the oracle-backed `SimulatedProvider` (configurable error rate and latency, simulated time), so the
hierarchy can be studied without a network: its plan is the expert's next five motions from the scope's
current pose, rolled forward on the clean geometry, with a share of wrong steps.

Ablations switch parts off: `preop=False`, `llm=False`, `critic=None`, `consensus=False` (the strategic
proposal is executed without the top-K check), top-K values. A decision with no action (preop rejected, the
LLM being waited for or its answer rejected) holds the scope in place for the cycle.
Per trial, `trial_extras` reports decision sources, trigger counts, compute and LLM waiting time.
"""
from __future__ import annotations

import collections
import time
from typing import Callable

import jax
import numpy as np

from broncho_jax import actions as A
from broncho_jax.agents import consensus as consensus_lib, llm as llm_lib, preop as preop_lib, providers
from broncho_jax.agents.strategic import CycleContext, StrategicAgent
from broncho_jax.sim import env as env_lib, planner
from broncho_jax.sim.camera import scaled_camera

# logits_fn(obs (B, P+1, H, W, 3) uint8, goal (B, H, W, 3) uint8) -> (B, 7) logits
LogitsFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class _AcceptAll(consensus_lib.Consensus):
  """Consensus off: every strategic proposal is executed as proposed (the ablation's comparison point)."""

  def __init__(self, critic=None):
    super().__init__(preop_topk=7, llm_topk=7, critic=critic)


def oracle_plan(env: env_lib.BatchedEnv, row: int, steps: int = 5) -> list[int]:
  """The expert's next `steps` motion actions for scope `row` of a batched environment."""
  state = jax.tree.map(lambda x: x[row], env.states)
  return env_lib.expert_plan(env.single.scene, env.plans[row], state, int(np.asarray(env.subgoal)[row]), env.cfg,
                             steps)


class HierarchicalController:
  def __init__(self, logits_fn: LogitsFn, *, preop: bool = True, llm: bool = True, critic=None,
               consensus: bool = True, preop_topk: int = 3, llm_topk: int = 5, llm_error_rate: float = 0.2,
               llm_malformed_rate: float = 0.0, llm_latency_s: float = 42.3, llm_latency_jitter_s: float = 7.8,
               llm_trigger_offset: int = 1, seed: int = 0):
    self.logits_fn, self.critic = logits_fn, critic
    self.use_preop, self.use_llm, self.use_consensus = preop, llm, consensus
    self.preop_topk, self.llm_topk = preop_topk, llm_topk
    self.llm_kw = dict(error_rate=llm_error_rate, malformed_rate=llm_malformed_rate, latency_s=llm_latency_s,
                       latency_jitter_s=llm_latency_jitter_s, simulated_time=True)
    self.llm_trigger_offset, self.seed = llm_trigger_offset, seed
    self.camera = scaled_camera()

  # --- run_trials hooks -----------------------------------------------------------------------------
  def bind(self, env: env_lib.BatchedEnv) -> None:
    self.env = env
    if hasattr(self.logits_fn, "bind"):   # a bundle's stream states start afresh with the trials
      self.logits_fn.bind(env)
    b = len(env.plans)
    self.agents, self.providers = [], []
    for i, plan in enumerate(env.plans):
      cons = (consensus_lib.Consensus(self.preop_topk, self.llm_topk, critic=self.critic) if self.use_consensus
              else _AcceptAll(critic=self.critic))
      guide = None
      if self.use_llm:
        prov = providers.SimulatedProvider(lambda i=i: oracle_plan(self.env, i), seed=self.seed * 1000 + i,
                                           **self.llm_kw)
        self.providers.append(prov)
        guide = llm_lib.LLMGuidance(prov, trigger_generation_offset=self.llm_trigger_offset, backoff_s=0.0)
      self.agents.append(StrategicAgent(
          preop=preop_lib.PreopGuidance(plan.preop_actions) if self.use_preop else None, llm=guide,
          consensus=cons, monitor=preop_lib.TriggerMonitor()))
    self.terminal_gen = [int(env.single.tree.branches[p.terminal_branch].generation) for p in env.plans]
    self._arrows: dict[tuple[int, int], np.ndarray] = {}
    self.compute_s = np.zeros(b)
    self.llm_wait_s = np.zeros(b)

  def trial_extras(self, i: int) -> dict:
    log = self.agents[i].log
    sources = collections.Counter(e["source"] for e in log)
    triggers = collections.Counter(e["trigger"] for e in log if e["trigger"])
    return {"sources": dict(sources), "triggers": dict(triggers),
            "llm_calls": self.providers[i].calls if self.use_llm else 0,
            "critic_calls": int(sum(1 for e in log if e["source"] == "critic")),
            "compute_s": float(self.compute_s[i]), "llm_wait_s": float(self.llm_wait_s[i]),
            "decision_log": log}

  # --- one control cycle for every scope -------------------------------------------------------------
  def _arrow(self, i: int, j: int) -> np.ndarray:
    if (i, j) not in self._arrows:
      self._arrows[(i, j)] = planner.arrow_prompt(self.env.goals[i, j], self.env.plans[i], j, self.camera)
    return self._arrows[(i, j)]

  def __call__(self, hist: np.ndarray, goal: np.ndarray, active: np.ndarray):
    t0 = time.perf_counter()
    logits = np.asarray(self.logits_fn(hist, goal))
    share = (time.perf_counter() - t0) / max(int(active.sum()), 1)  # the batched call, split over the scopes
    b = len(logits)
    actions, hold = np.full(b, int(A.Action.SWITCH)), np.zeros(b, bool)
    sub = np.asarray(self.env.subgoal)
    for i in np.flatnonzero(active):
      plan, j = self.env.plans[i], int(sub[i])
      ctx = CycleContext(logits=logits[i], subgoal_index=j, step=self.env.t, target=plan.target,
                         num_subgoals=plan.num_subgoals, subgoal_generation=int(plan.subgoal_generation[j]),
                         terminal_generation=self.terminal_gen[i], observation=hist[i, -1],
                         arrow_view=self._arrow(i, j), target_view=goal[i], history_frames=hist[i])
      t1 = time.perf_counter()
      d = self.agents[i].step(ctx)
      self.compute_s[i] += share + (time.perf_counter() - t1)
      if self.use_llm and d.info.get("llm_latency_s") is not None:
        self.llm_wait_s[i] += float(d.info["llm_latency_s"])
      if d.action is None:
        hold[i] = True
      else:
        actions[i] = int(d.action)
    return actions, hold
