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

`hierarchy="paper"` is the paper's rules as above. `hierarchy="ours"` adds agents/navigator.py in front of
them: a topological map of each plan's planning flight (one node per planned step: its virtual view and the
expert's action there), relocalisation of the live frame on it, dense priors from the node the scope is at
(replacing the sparse per-keyframe priors; `dense_prior=False` keeps the paper's), switch oversight (veto a
premature switch, re-synchronise the subgoal counter; `oversight=False`), and the critic ranking every
differing candidate (`critic_all`; skipped without a critic).

Per trial, `trial_extras` reports decision sources, trigger counts, compute and LLM waiting time, and a
decision log of every cycle (who decided, who proposed what, whether the executed action was in the expert's
acceptable set), summarised by component in `components` (`summarize_components`).
"""
from __future__ import annotations

import collections
import time
from collections.abc import Callable

import jax
import numpy as np

from broncho_jax import actions as A
from broncho_jax.agents import consensus as consensus_lib
from broncho_jax.agents import llm as llm_lib
from broncho_jax.agents import navigator as nav_lib
from broncho_jax.agents import preop as preop_lib
from broncho_jax.agents import providers
from broncho_jax.agents.strategic import CycleContext, StrategicAgent
from broncho_jax.eval import route_map
from broncho_jax.eval.controllable import ExpertProbe
from broncho_jax.sim import env as env_lib
from broncho_jax.sim import planner
from broncho_jax.sim.camera import scaled_camera

# logits_fn(obs (B, P+1, H, W, 3) uint8, goal (B, H, W, 3) uint8) -> (B, 7) logits
LogitsFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


HIERARCHIES = ("paper", "ours")


class _AcceptAll(consensus_lib.Consensus):
  """Consensus off: every strategic proposal is executed as proposed (the ablation's comparison point)."""

  def __init__(self, critic=None, rank_all=False):
    super().__init__(preop_topk=7, llm_topk=7, critic=critic, rank_all=rank_all)


def summarize_components(log: list[dict]) -> dict[str, dict]:
  """Per component: proposed (cycles it put an action forward), accepted (cycles its action was executed),
  rejected (proposed, not executed), acceptable_when_accepted (share of its executed actions inside the
  expert's acceptable set). A source "X_rejected" is component X's rejection; "hold" moves nothing."""
  out: dict[str, dict] = {}
  blank = lambda: {"proposed": 0, "accepted": 0, "rejected": 0, "_ok": 0, "_judged": 0}
  for e in log:
    for comp in e["proposals"]:
      out.setdefault(comp, blank())["proposed"] += 1
    src = e["source"]
    if e["action"] is not None and not src.endswith("_rejected") and src != "hold":
      c = out.setdefault(src, blank())
      c["accepted"] += 1
      if e["acceptable"] is not None:
        c["_judged"] += 1
        c["_ok"] += int(e["acceptable"])
  for c in out.values():
    c["proposed"] = max(c["proposed"], c["accepted"])   # a component that decides without proposing first
    c["rejected"] = c["proposed"] - c["accepted"]
    ok, judged = c.pop("_ok"), c.pop("_judged")
    c["acceptable_when_accepted"] = ok / judged if judged else None
  return out


def _paper_proposals(d: consensus_lib.Decision, reactive: int) -> dict[str, int]:
  """Who proposed what in a cycle the paper's rules decided (read from the decision's source and info)."""
  props = {"reactive": reactive}
  if d.source in ("preop", "preop_rejected"):
    props["preop"] = int(d.info.get("proposal", d.action if d.action is not None else 0))
  plan = d.info.get("proposal")
  if isinstance(plan, list) and plan:
    props["llm"] = int(plan[0])
  if d.source == "critic":
    props["critic"] = int(d.action)
  return props


def oracle_plan(env: env_lib.BatchedEnv, row: int, steps: int = 5) -> list[int]:
  """The expert's next `steps` motion actions for scope `row` of a batched environment."""
  state = jax.tree.map(lambda x: x[row], env.states)
  return env_lib.expert_plan(env.single.scene, env.plans[row], state, int(np.asarray(env.subgoal)[row]), env.cfg,
                             steps)


class HierarchicalController:
  def __init__(self, logits_fn: LogitsFn, *, preop: bool = True, llm: bool = True, critic=None,
               consensus: bool = True, preop_topk: int = 3, llm_topk: int = 5, llm_error_rate: float = 0.2,
               llm_malformed_rate: float = 0.0, llm_latency_s: float = 42.3, llm_latency_jitter_s: float = 7.8,
               llm_trigger_offset: int = 1, seed: int = 0, hierarchy: str = "paper", dense_prior: bool = True,
               oversight: bool = True, critic_all: bool = True, navigator: dict | None = None):
    if hierarchy not in HIERARCHIES:
      raise ValueError(f"unknown hierarchy {hierarchy!r}; use one of {HIERARCHIES}")
    self.hierarchy, self.ours = hierarchy, hierarchy == "ours"
    nav_kw = {**(navigator or {})}
    if "off_route" in nav_kw:   # a config's lists: hashable tuples (the route maps are cached by them)
      nav_kw["off_route"] = tuple(tuple(int(a) for a in seq) for seq in nav_kw["off_route"])
    self.nav_cfg = nav_lib.NavigatorConfig(dense_prior=dense_prior, oversight=oversight, topk=preop_topk, **nav_kw)
    self.rank_all = self.ours and critic_all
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
    # The expert's acceptable sets for the decision log; a controllable agent's probe is shared, so the
    # oracle's memory advances once per cycle.
    self.probe = getattr(self.logits_fn, "probe", None)
    if self.probe is None:
      self.probe = ExpertProbe()
      self.probe.bind(env)
    b = len(env.plans)
    self.agents, self.providers, self.navigators = [], [], []
    self.cycle_logs: list[list[dict]] = [[] for _ in range(b)]
    for i, plan in enumerate(env.plans):
      cons = (consensus_lib.Consensus(self.preop_topk, self.llm_topk, critic=self.critic, rank_all=self.rank_all)
              if self.use_consensus else _AcceptAll(critic=self.critic, rank_all=self.rank_all))
      nav = None
      if self.ours and (self.nav_cfg.dense_prior or self.nav_cfg.oversight):
        route = route_map.dense_route(env, plan, self.nav_cfg.off_route)
        nav = nav_lib.DenseNavigator(*route, cfg=self.nav_cfg)
      self.navigators.append(nav)
      # Ours' dense priors replace the sparse per-keyframe ones (the trigger-driven vote over them).
      sparse_preop = self.use_preop and not (self.ours and self.nav_cfg.dense_prior)
      guide = None
      if self.use_llm:
        prov = providers.SimulatedProvider(lambda i=i: oracle_plan(self.env, i), seed=self.seed * 1000 + i,
                                           **self.llm_kw)
        self.providers.append(prov)
        guide = llm_lib.LLMGuidance(prov, trigger_generation_offset=self.llm_trigger_offset, backoff_s=0.0)
      self.agents.append(StrategicAgent(
          preop=preop_lib.PreopGuidance(plan.preop_actions) if sparse_preop else None, llm=guide,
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
            "decision_log": log, "cycle_log": self.cycle_logs[i],
            "components": summarize_components(self.cycle_logs[i])}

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
      ranked = consensus_lib.topk_from_logits(logits[i])
      d, props = None, {}
      nav, monitor = self.navigators[i], self.agents[i].monitor
      if nav is not None and self.agents[i].preop is None and monitor.check() == preop_lib.STAGNATION:
        # The paper's stagnation rule (8 bends without a translation: query, then enforce a forward) sits behind
        # the sparse priors' query, which the dense priors replace: without this it never fired, and a bend the
        # articulation limit refused repeated for ever (LB3, mirrored 1.0: the prior Up 54 cycles in a row, the
        # view and the matched node unchanged). It keeps its precedence; the paper's agent enforces the forward.
        monitor.queried(preop_lib.STAGNATION)
      if nav is not None and not monitor.forward_enforced:
        d, props = nav.decide(ranked, hist[i, -1], j)
      if d is not None:       # ours decided: the paper's trigger monitor still sees what was executed
        self.agents[i].monitor.record(d.action)
        props = {"reactive": ranked[0], **props}
      else:
        d = self.agents[i].step(ctx)
        props = {**_paper_proposals(d, ranked[0]), **props}
      self.compute_s[i] += share + (time.perf_counter() - t1)
      if self.navigators[i] is not None:
        self.navigators[i].record(d.action, d.source)
      ok = None if d.action is None else bool(self.probe.decision(i)[1][int(d.action)])
      self.cycle_logs[i].append({"step": int(self.env.t), "source": d.source, "action": d.action,
                                 "acceptable": ok, "proposals": props, "subgoal": j})
      if self.use_llm and d.info.get("llm_latency_s") is not None:
        self.llm_wait_s[i] += float(d.info["llm_latency_s"])
      if d.action is None:
        hold[i] = True
      else:
        actions[i] = int(d.action)
    return actions, hold
