"""Consensus cases (accept / reject / critic) and the strategic agent's per-cycle behaviour."""
import time
import types

import numpy as np
import pytest

from broncho_jax.actions import Action
from broncho_jax.agents import (Consensus, CycleContext, LLMGuidance, PreopGuidance, SimulatedProvider,
                                StrategicAgent, StrategicProposal, TriggerMonitor, topk_from_logits)

F, B, L, R, U, D, S = (int(a) for a in Action)
RANKED = [R, F, U, D, L, B, S]   # reactive ranking, best first: Left is 5th, Backward 6th


def logits_for(ranked):
  out = np.zeros(7)
  out[list(ranked)] = np.arange(7, 0, -1)
  return out


def test_topk_from_logits_is_a_stable_descending_sort():
  assert topk_from_logits(logits_for(RANKED)) == RANKED
  assert topk_from_logits(np.zeros(7)) == list(range(7))  # ties keep action order
  with pytest.raises(ValueError, match="finite"):
    topk_from_logits([np.nan] * 7)


@pytest.mark.parametrize("proposal,expected", [(R, R), (F, F), (U, U), (D, None), (B, None)])
def test_preop_executes_only_inside_top3(proposal, expected):
  d = Consensus().decide(RANKED, R, StrategicProposal("preop", (proposal,)))
  assert d.action == expected
  assert d.source == ("preop" if expected is not None else "preop_rejected")


def test_llm_inside_top5_is_executed_without_the_critic():
  def critic(*_):
    raise AssertionError("the critic must not run on consensus")
  d = Consensus(critic=critic).decide(RANKED, R, StrategicProposal("llm", (L, L, F, F, F)))
  assert (d.action, d.source, d.info["rank"]) == (L, "llm", 4)


@pytest.mark.parametrize("best,action,winner", [(0, B, "llm"), (1, R, "reactive")])
def test_llm_conflict_goes_to_the_critic(best, action, winner):
  seen = {}

  def critic(history, candidates, target):
    seen.update(history=history, candidates=candidates.copy(), target=target)
    scores = np.array([0.2, 0.5]) if best == 0 else np.array([0.5, 0.2])  # LPIPS-like: lower is better
    return scores, best

  hist, target = np.zeros((2, 4, 4, 3), np.uint8), np.ones((4, 4, 3), np.uint8)
  d = Consensus(critic=critic).decide(RANKED, R, StrategicProposal("llm", (B, F, F, L, L)),
                                      history_frames=hist, target_view=target)
  assert (d.action, d.source, d.info["winner"]) == (action, "critic", winner)
  assert seen["candidates"].dtype == np.int32
  np.testing.assert_array_equal(seen["candidates"], [[B, F, F, L, L], [R] * 5])
  assert seen["history"] is hist and seen["target"] is target


def test_short_remaining_plan_is_padded_to_the_critics_horizon():
  got = []
  Consensus(critic=lambda h, c, t: (got.append(c) or [0.0, 1.0], 0)).decide(
      RANKED, R, StrategicProposal("llm", (B, L)))
  np.testing.assert_array_equal(got[0], [[B, L, L, L, L], [R] * 5])


def test_llm_conflict_without_a_usable_critic_executes_the_reactive_action():
  d = Consensus().decide(RANKED, R, StrategicProposal("llm", (B,) * 5))
  assert (d.action, d.source) == (R, "reactive") and "no critic" in d.info["fallback"]
  for bad in (lambda *_: ([0.1, 0.2], 2), lambda *_: ([np.nan, 0.2], 0), lambda *_: ([0.1], 0),
              lambda *_: 1 / 0):
    d = Consensus(critic=bad).decide(RANKED, R, StrategicProposal("llm", (B,) * 5))
    assert (d.action, d.source) == (R, "reactive") and "critic error" in d.info["fallback"]


def test_enforced_forward_reactive_default_and_bad_input():
  c = Consensus()
  assert (c.decide(RANKED, R, enforce_forward=True).action, c.decide(RANKED, R).source) == (F, "reactive")
  assert c.decide(RANKED, S).action == S
  with pytest.raises(ValueError, match="distinct"):
    c.decide([R, F, U, D], R)
  with pytest.raises(ValueError, match="distinct"):
    c.decide([R, R, U, D, L], R)
  with pytest.raises(ValueError, match="motion actions"):
    StrategicProposal("llm", (S,))
  with pytest.raises(ValueError, match="source"):
    StrategicProposal("oracle", (F,))


# --- the strategic agent ----------------------------------------------------------------------------------

def ctx(ranked, step, subgoal=0, gen=0, terminal=5):
  frame = np.zeros((8, 8, 3), np.uint8)
  return CycleContext(logits=logits_for(ranked), subgoal_index=subgoal, step=step, subgoal_generation=gen,
                      terminal_generation=terminal, num_subgoals=3, observation=frame, arrow_view=frame,
                      target_view=frame, history_frames=frame[None])


def test_agent_stagnation_queries_preop_then_enforces_forward():
  bends = [L, U, R, D, F, B, S]                 # reactive prefers Left; Up is 2nd (inside top-3)
  agent = StrategicAgent(PreopGuidance([U, R]), monitor=TriggerMonitor())
  sources = [agent.step(ctx(bends, t)).source for t in range(8)]
  assert sources == ["reactive"] * 8
  d = agent.step(ctx(bends, 8))                 # 8 bends executed: stagnation -> preop vote (Up) -> top-3
  assert (d.action, d.source, d.info["trigger"]) == (U, "preop", "stagnation")
  d = agent.step(ctx(bends, 9))
  assert (d.action, d.source, d.info["rule"]) == (F, "preop", "enforced_forward")
  assert agent.step(ctx(bends, 10)).source == "reactive"
  assert [e["source"] for e in agent.log][8:] == ["preop", "preop", "reactive"]


def test_agent_forward_bias_rejected_prior_moves_nothing():
  fwd = [F, L, U, R, D, B, S]                   # Down is 5th: outside top-3
  agent = StrategicAgent(PreopGuidance([D]))
  for t in range(3):
    assert agent.step(ctx(fwd, t)).action == F
  d = agent.step(ctx(fwd, 3))
  assert (d.action, d.source, d.info["trigger"]) == (None, "preop_rejected", "forward_bias")
  assert [agent.step(ctx(fwd, t)).source for t in range(4, 7)] == ["reactive"] * 3  # counters restarted
  assert agent.step(ctx(fwd, 7)).source == "preop_rejected"


def test_agent_llm_at_penultimate_bifurcation_holds_then_follows_plan():
  provider = SimulatedProvider(lambda: [L, L, F, F, F], latency_s=42.0, simulated_time=True)
  agent = StrategicAgent(PreopGuidance([F]), LLMGuidance(provider, timeout_s=60.0), Consensus())
  ranked = [R, U, F, D, L, B, S]                # Left and Forward both in the top-5
  assert agent.step(ctx(ranked, 0, gen=3, terminal=5)).source == "reactive"   # before generation 4
  d = agent.step(ctx(ranked, 1, gen=4, terminal=5))
  assert (d.action, d.source) == (None, "hold") and d.info["plan"] == [L, L, F, F, F]
  assert agent.log[-1]["latency_s"] == pytest.approx(42.0)
  actions = [agent.step(ctx(ranked, t, gen=4, terminal=5)) for t in range(2, 7)]
  assert [(x.action, x.source) for x in actions] == [(L, "llm"), (L, "llm"), (F, "llm"), (F, "llm"), (F, "llm")]
  # The plan's three Forwards count for the forward-bias rule like any executed action.
  d = agent.step(ctx(ranked, 7, gen=4, terminal=5))
  assert (d.action, d.source, d.info["trigger"]) == (F, "preop", "forward_bias")
  assert agent.step(ctx(ranked, 8, gen=4, terminal=5)).source == "reactive"    # one LLM query per trial
  assert provider.calls == 1
  agent.reset()
  assert agent.step(ctx(ranked, 0, gen=4, terminal=5)).source == "hold"       # a new trial queries again


def test_agent_drops_the_plan_when_the_critic_prefers_reactive():
  provider = SimulatedProvider(lambda: [B, B, B, B, B], simulated_time=True)
  agent = StrategicAgent(None, LLMGuidance(provider, trigger_generation_offset=0),
                         Consensus(critic=lambda h, c, t: ([0.9, 0.1], 1)))
  ranked = [R, U, F, D, L, B, S]                # Backward is 6th: conflict
  assert agent.step(ctx(ranked, 0, gen=5, terminal=5)).source == "hold"
  d = agent.step(ctx(ranked, 1, gen=5, terminal=5))
  assert (d.action, d.source, d.info["winner"]) == (R, "critic", "reactive")
  assert agent.pending_plan == () and agent.step(ctx(ranked, 2, gen=5, terminal=5)).source == "reactive"


def test_agent_rejected_answer_is_logged_and_moves_nothing():
  provider = SimulatedProvider(lambda: [L] * 5, malformed_rate=1.0, simulated_time=True)
  agent = StrategicAgent(None, LLMGuidance(provider))
  d = agent.step(ctx(RANKED, 0, gen=4, terminal=5))
  assert (d.action, d.source) == (None, "llm_rejected") and d.info["reason"].startswith("rejected")
  assert agent.log[0]["reason"] == d.info["reason"]
  assert agent.step(ctx(RANKED, 1, gen=4, terminal=5)).source == "reactive"


def test_async_query_holds_every_cycle_until_answered_then_follows_the_plan():
  provider = SimulatedProvider(lambda: [L, L, F, F, F], latency_s=0.3)
  agent = StrategicAgent(None, LLMGuidance(provider), llm_async=True)
  ranked = [R, U, F, D, L, B, S]
  decisions = []
  for t in range(200):
    decisions.append(agent.step(ctx(ranked, t, gen=4, terminal=5)))
    if decisions[-1].source != "hold":
      break
    time.sleep(0.02)
  holds = [d for d in decisions if d.source == "hold"]
  assert len(holds) >= 3 and all(d.action is None and d.info["pending"] for d in holds)
  assert (decisions[-1].action, decisions[-1].source) == (L, "llm")  # the answering cycle already moves
  assert [agent.step(ctx(ranked, 300 + t, gen=4, terminal=5)).action for t in range(4)] == [L, F, F, F]
  assert provider.calls == 1 and agent.step(ctx(ranked, 400, gen=4, terminal=5)).source == "reactive"
  agent.close()


def test_reset_abandons_an_async_query_without_charging_the_next_trial():
  provider = SimulatedProvider(lambda: [L] * 5, latency_s=0.2)
  llm = LLMGuidance(provider)
  agent = StrategicAgent(None, llm, llm_async=True)
  assert agent.step(ctx(RANKED, 0, gen=4, terminal=5)).source == "hold"
  agent.reset()
  time.sleep(0.35)                              # the abandoned call finishes in the background
  assert llm.queries == 0 and agent.pending_plan == ()
  assert agent.step(ctx(RANKED, 0, gen=4, terminal=5)).info["pending"]
  agent.close()


def test_runtime_style_context_is_accepted():
  # The runtime loop's DecisionContext: frame/goal instead of observation/target_view, no generations.
  frame = np.zeros((8, 8, 3), np.uint8)
  runtime_ctx = types.SimpleNamespace(step=3, frame=frame, goal=frame, subgoal_index=1, num_subgoals=4,
                                      logits=logits_for(RANKED), topk=np.asarray(RANKED), reactive_action=R,
                                      time_s=9.0)
  c = CycleContext.coerce(runtime_ctx)
  assert c.observation is frame and c.target_view is frame and c.terminal_generation == 0
  agent = StrategicAgent(PreopGuidance([F, F]), LLMGuidance(SimulatedProvider(lambda: [L] * 5)))
  assert agent.step(runtime_ctx).source == "reactive"  # unknown generations: the LLM is never asked
