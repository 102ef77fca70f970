"""LLM guidance: the penultimate-bifurcation trigger, prompt templates, and failure containment."""
import numpy as np
import pytest

from broncho_jax.agents import LLMGuidance, NavigationContext, PromptTemplates, SimulatedProvider

FRAME = np.zeros((6, 8, 3), np.uint8)


def nav(gen, terminal=5):
  return NavigationContext(subgoal_generation=gen, terminal_generation=terminal)


def test_trigger_at_the_penultimate_bifurcation_once_per_trial():
  g = LLMGuidance(SimulatedProvider(lambda: [0] * 5, simulated_time=True))
  # Terminal segment at generation 5: the penultimate bifurcation leads into generation 4.
  assert [g.should_query(nav(k)) for k in range(7)] == [False] * 4 + [True] * 3
  assert [int(a) for a in g.query(FRAME, FRAME, nav(4)).plan.actions] == [0] * 5   # the oracle's plan, no errors
  assert not g.should_query(nav(4))
  g.reset()
  assert g.should_query(nav(5))


def test_trigger_offset_and_routes_without_that_bifurcation():
  last = LLMGuidance(SimulatedProvider(lambda: [0] * 5), trigger_generation_offset=0)
  assert [last.should_query(nav(k)) for k in (3, 4, 5)] == [False, False, True]
  penultimate = LLMGuidance(SimulatedProvider(lambda: [0] * 5))
  assert not any(penultimate.should_query(nav(k, terminal)) for terminal in (0, 1) for k in range(4))
  assert penultimate.should_query(nav(1, terminal=2))
  with pytest.raises(ValueError, match="trigger_generation_offset"):
    LLMGuidance(SimulatedProvider(lambda: [0] * 5), trigger_generation_offset=-1)


def test_user_prompt_fields_and_custom_templates():
  t = PromptTemplates()
  text = t.user(NavigationContext(step=12, target="LB6", subgoal_index=0, num_subgoals=7, subgoal_generation=3,
                                  terminal_generation=4, recent_actions=(0, 2, 6)))
  assert "step 12" in text and "LB6" in text and "subgoal 1 of 7" in text and "Forward, Left, Switch" in text
  assert "$" not in t.system() and "Forward, Backward, Left, Right, Up, Down" in t.system()
  custom = PromptTemplates(system="Plan $plan_steps moves.", user="Go to $target; cost $$5.")
  assert custom.system() == "Plan 5 moves." and custom.user(NavigationContext(target="RB2")) == "Go to RB2; cost $5."
  with pytest.raises(ValueError, match="unknown fields"):
    PromptTemplates(user="Go to $targte")
  with pytest.raises(ValueError, match="malformed"):
    PromptTemplates(user="costs $ 5")


def test_bad_frames_fail_early_and_provider_bugs_do_not_escape():
  g = LLMGuidance(SimulatedProvider(lambda: [0] * 5))
  with pytest.raises(ValueError, match="observation"):
    g.query(np.zeros((6, 8), np.uint8), FRAME, nav(4))
  with pytest.raises(ValueError, match="arrow_view"):
    g.query(FRAME, FRAME.astype(np.float32), nav(4))

  class Buggy:
    name = "buggy"

    def complete(self, system, user, images, timeout_s):
      return {}["missing"]

  result = LLMGuidance(Buggy()).query(FRAME, FRAME, nav(4))
  assert result.plan is None and result.reason.startswith("provider bug: KeyError")
