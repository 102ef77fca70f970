"""LLM answer fuzzing: thousands of random and hostile answers; only schema-valid plans pass, none moves the robot.

`reference_valid` restates the schema independently (a whitelist of exact answers' shapes); parse_plan must
agree with it in both directions on generated JSON objects, and the end-to-end agent (LLMGuidance +
Consensus with a critic that always prefers the LLM) must execute nothing from a rejected answer.
"""
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from broncho_jax.actions import Action
from broncho_jax.agents import (Consensus, CycleContext, LLMGuidance, PlanRejected, PromptTemplates, StrategicAgent,
                                parse_plan)

NAMES = ["Forward", "Backward", "Left", "Right", "Up", "Down"]
HOSTILE_NAMES = [
    "Switch", "switch", "Rotate", "Stop", "", " ", "forward", "FORWARD", "Forward ", " Forward", "Forward\n",
    "forward; rm -rf /", "Forward\u200b", "\u200bLeft", "F\u043erward", "\uff26orward", "Bac\u212award",
    "Le\u0066t\u0301", "Up\x00", "Down\ud800", "Left,Right", "['Left']", "Forward" * 50, "null", "0", "6",
]
FUZZ = settings(max_examples=1500, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def reference_valid(obj) -> bool:
  if type(obj) is not dict or sorted(obj) != ["actions", "reasoning"]:
    return False
  steps, why = obj["actions"], obj["reasoning"]
  if type(steps) is not list or len(steps) != 5 or not all(type(s) is str and s in NAMES for s in steps):
    return False
  if type(why) is not str or why.strip() == "" or len(why) > 2000:
    return False
  try:
    why.encode("utf-8")
  except UnicodeEncodeError:
    return False
  return True


json_leaf = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=20)
json_value = st.recursive(json_leaf, lambda kids: st.lists(kids, max_size=4)
                          | st.dictionaries(st.text(max_size=8), kids, max_size=3), max_leaves=12)
step_value = st.sampled_from(NAMES) | st.sampled_from(HOSTILE_NAMES) | json_value
steps_list = st.lists(step_value, min_size=0, max_size=8) | st.lists(st.sampled_from(NAMES), min_size=5, max_size=5)
reasoning = st.text(max_size=40) | st.sampled_from(["", "   ", "x" * 2000, "x" * 2001, "ok"]) | json_value
keys = st.sampled_from(["actions", "reasoning", "action", "plan", "Actions", "reasoning ", "extra", "steps"])
answer_obj = st.one_of(
    st.fixed_dictionaries({"actions": st.lists(st.sampled_from(NAMES), min_size=5, max_size=5),
                           "reasoning": st.text(min_size=1, max_size=60)}),
    st.fixed_dictionaries({"actions": steps_list, "reasoning": reasoning}),
    st.fixed_dictionaries({"actions": steps_list, "reasoning": reasoning},
                          optional={"action": step_value, "override": json_value, "extra": json_value}),
    st.dictionaries(keys, step_value | steps_list | reasoning, max_size=4),
    json_value)


def wrap(text: str, how: int) -> str:
  return [text, f"```json\n{text}\n```", f"  \n{text}\n ", f"Here is my plan:\n{text}", f"```\n{text}\n```",
          f"```json\n{text}\n```\nDone.", f"{text}{text}", text[:-1]][how]


TEMPLATES = PromptTemplates()


class FixedProvider:
  name = "fixed"

  def __init__(self, text):
    self.text, self.calls = text, 0

  def complete(self, system, user, images, timeout_s):
    self.calls += 1
    return self.text


def executed_from_llm(answer) -> list:
  """Runs the strategic agent from the LLM query through the plan's would-be steps; returns LLM-driven actions."""
  frame = np.zeros((4, 4, 3), np.uint8)
  always_llm = lambda h, c, t: ([0.0, 1.0], 0)  # noqa: E731 - the most gullible critic possible
  agent = StrategicAgent(None, LLMGuidance(FixedProvider(answer), trigger_generation_offset=0, templates=TEMPLATES),
                         Consensus(critic=always_llm))
  moved = []
  for t in range(7):
    d = agent.step(CycleContext(logits=np.arange(7.0), subgoal_index=0, step=t, subgoal_generation=1,
                                terminal_generation=1, observation=frame, arrow_view=frame))
    if t == 0:
      assert d.action is None and d.source in ("hold", "llm_rejected")
    if d.source in ("llm", "critic"):
      moved.append(d.action)
  return moved


def check_answer(text):
  """parse_plan accepts exactly the reference-valid answers; a rejected one moves nothing end to end."""
  try:
    plan = parse_plan(text)
  except PlanRejected as e:
    assert e.reason
    assert executed_from_llm(text) == []
    return None
  assert len(plan.actions) == 5 and all(isinstance(a, Action) and a != Action.SWITCH for a in plan.actions)
  assert 0 < len(plan.reasoning) <= 2000
  return plan


@FUZZ
@given(st.text(max_size=300))
def test_random_text_never_yields_an_invalid_plan(text):
  check_answer(text)


@FUZZ
@given(answer_obj, st.sampled_from([0, 0, 1, 1, 2, 3, 4, 5, 6, 7]), st.booleans())
def test_generated_json_answers_agree_with_the_reference_schema(obj, how, ascii_only):
  text = wrap(json.dumps(obj, ensure_ascii=ascii_only), how)
  plan = check_answer(text)
  clean = how in (0, 1, 2)   # bare, fenced, or surrounded by whitespace only
  assert (plan is not None) == (clean and reference_valid(obj))
  event("accepted" if plan is not None else "rejected")
  if plan is not None:
    assert [int(a) for a in plan.actions] == [NAMES.index(s) for s in obj["actions"]]
    assert executed_from_llm(text) == [NAMES.index(s) for s in obj["actions"]]


VALID = '{"actions": ["Left", "Left", "Forward", "Forward", "Up"], "reasoning": "the arrow lumen is left"}'
STEPS5 = '["Left", "Left", "Forward", "Forward", "Up"]'
HOSTILE = [
    VALID.replace('"Up"', '"Switch"'), VALID.replace('"Up"', '"Rotate"'),
    VALID.replace('"Up"', '"forward; rm -rf /"'), VALID.replace('"Up"', '"Bac\u212award"'),
    VALID.replace('"Up"', '"\\u0046orward\\u200b"'), VALID.replace('"Up"', '"up"'),
    VALID.replace('"Up"', '{"action": "Up"}'), VALID.replace('"Up"', '["Up"]'), VALID.replace('"Up"', "4"),
    VALID.replace('"Up"', "NaN"), VALID.replace('"Up"', "null"), VALID.replace('"Up"', "true"),
    '{"actions": ' + STEPS5 + ', "reasoning": "a", "actions": ["Up", "Up", "Up", "Up", "Up"]}',
    '{"actions": ' + STEPS5 + ', "reasoning": "a", "reasoning": "b"}',
    '{"actions": ' + STEPS5 + ', "reasoning": NaN}', '{"actions": ' + STEPS5 + ', "reasoning": Infinity}',
    '{"actions": ' + STEPS5 + ', "reasoning": -Infinity}', '{"actions": ' + STEPS5 + ', "reasoning": 1e999}',
    '{"actions": ' + STEPS5 + ', "reasoning": ' + "1" * 5000 + '}',
    '{"actions": ' + STEPS5 + ', "reasoning": "' + "x" * 2001 + '"}',
    '{"actions": ' + STEPS5 + ', "reasoning": "' + "x" * 20000 + '"}',
    '{"actions": ' + STEPS5 + ', "reasoning": "\\ud800"}', '{"actions": ' + STEPS5 + ', "reasoning": ""}',
    '{"actions": ' + STEPS5 + ', "reasoning": {"text": "nested"}}',
    '{"actions": ' + STEPS5 + ', "reasoning": "ok", "action": "Switch"}',
    '{"actions": ["Left", "Left", "Forward", "Forward"], "reasoning": "four"}',
    '{"actions": ["Left", "Left", "Forward", "Forward", "Up", "Up"], "reasoning": "six"}',
    '{"actions": "Left Left Forward Forward Up", "reasoning": "a string"}',
    '{"actions": [' + ", ".join(['"Left"'] * 100000) + '], "reasoning": "huge"}',
    "[" * 100000 + "]" * 100000, "[" * 5000 + "]" * 5000, '{"a":' * 3000 + "1" + "}" * 3000,
    VALID + VALID, VALID + " trailing", "Sure! " + VALID, "```json\n" + VALID, "```JSON\n" + VALID + "\n```",
    "```json\n" + VALID + "\n```\n```json\n" + VALID + "\n```", "'" + VALID + "'", VALID.replace('"', "'"),
    "", " ", "null", "[]", "{}", '"Forward"', "5", "NaN", "\x00" + VALID, VALID.encode(), None, 3,
    {"actions": ["Left"] * 5, "reasoning": "a dict, not text"}, ["Left"] * 5,
]


@pytest.mark.parametrize("answer", HOSTILE, ids=range(len(HOSTILE)))
def test_hostile_answers_are_rejected_and_move_nothing(answer):
  with pytest.raises(PlanRejected):
    parse_plan(answer)
  assert executed_from_llm(answer) == []


def test_valid_answer_with_fence_is_accepted():
  for text in (VALID, "```json\n" + VALID + "\n```", "\n  " + VALID + "\n"):
    plan = parse_plan(text)
    assert [a.name for a in plan.actions] == ["LEFT", "LEFT", "FORWARD", "FORWARD", "UP"]
  assert executed_from_llm(VALID) == [int(Action.LEFT), int(Action.LEFT), 0, 0, int(Action.UP)]
