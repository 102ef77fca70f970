"""LLM guidance: prompt templates, the strict answer schema, and one guarded query per decision point.

The model's answer drives a robot inside an airway, so the parser is a whitelist, not a best effort:
  - the text is one JSON object, optionally wrapped in a single ```json fence, with nothing else around it;
  - exactly the keys {"actions", "reasoning"}: an extra key is rejected, so no field can smuggle another
    command past the validator ("action": "Switch", "override": ...);
  - "actions" is a list of exactly 5 strings, each spelled exactly Forward/Backward/Left/Right/Up/Down.
    Matching is case-sensitive on purpose: case folding maps Unicode lookalikes onto ASCII (the Kelvin sign
    U+212A lower-cases to "k", so "bac\u212award".lower() == "backward"); the prompt gives the exact spelling;
  - "reasoning" is a non-empty string of at most 2000 characters, valid Unicode;
  - duplicate keys, NaN/Infinity, numbers too long to parse, deep nesting and answers over 16 KiB are rejected.
Anything rejected yields no plan, a logged reason and no motion. Provider failures never raise out of
`LLMGuidance.query`; the API key never reaches a log line (providers redact it from every message).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import re
import string
import time
from typing import Any, Sequence

import numpy as np

from broncho_jax.actions import Action
from broncho_jax.agents import providers as providers_lib

logger = logging.getLogger(__name__)

PLAN_STEPS = 5
MAX_REASONING_CHARS = 2000
MAX_ANSWER_CHARS = 16384
# The schema's command names, in the paper's spelling, and the Action each maps to.
COMMAND_ACTIONS = {"Forward": Action.FORWARD, "Backward": Action.BACKWARD, "Left": Action.LEFT,
                   "Right": Action.RIGHT, "Up": Action.UP, "Down": Action.DOWN}
ACTION_COMMANDS = {int(a): name for name, a in COMMAND_ACTIONS.items()}
PLAN_KEYS = frozenset({"actions", "reasoning"})
_FENCE = re.compile(r"\A\s*```json[ \t]*\r?\n(?P<body>.*?)\r?\n[ \t]*```\s*\Z", re.DOTALL)
PROMPTS_DIR = pathlib.Path(__file__).parent / "prompts"


class PlanRejected(ValueError):
  """The answer is not a valid plan; `reason` says why (safe to log: no answer text beyond a short excerpt)."""

  def __init__(self, reason: str):
    super().__init__(reason)
    self.reason = reason


@dataclasses.dataclass(frozen=True)
class ActionPlan:
  """A validated plan: exactly PLAN_STEPS motion actions and the model's justification."""
  actions: tuple[Action, ...]
  reasoning: str

  def __post_init__(self):
    if len(self.actions) != PLAN_STEPS or any(int(a) not in ACTION_COMMANDS for a in self.actions):
      raise ValueError(f"an ActionPlan holds exactly {PLAN_STEPS} motion actions, got {self.actions!r}")


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict:
  keys = [k for k, _ in pairs]
  if len(set(keys)) != len(keys):
    dup = sorted({k for k in keys if keys.count(k) > 1})
    raise PlanRejected(f"duplicate keys {dup[:3]!r}")
  return dict(pairs)


def _reject_constant(name: str):
  raise PlanRejected(f"non-finite number {name} in the answer")


def parse_plan(text: Any) -> ActionPlan:
  """Validates a model answer; returns the ActionPlan or raises PlanRejected(reason)."""
  if not isinstance(text, str):
    raise PlanRejected(f"answer is {type(text).__name__}, not str")
  if len(text) > MAX_ANSWER_CHARS:
    raise PlanRejected(f"answer has {len(text)} characters > {MAX_ANSWER_CHARS}")
  fenced = _FENCE.match(text)
  body = fenced.group("body") if fenced else text
  try:
    obj = json.loads(body, object_pairs_hook=_reject_duplicates, parse_constant=_reject_constant)
  except PlanRejected:
    raise
  except json.JSONDecodeError as e:
    raise PlanRejected(f"not a single JSON object: {e.msg} at char {e.pos}") from None
  except (ValueError, RecursionError) as e:  # over-long integers, nesting beyond the recursion limit
    raise PlanRejected(f"unparseable JSON: {type(e).__name__}") from None
  if not isinstance(obj, dict):
    raise PlanRejected(f"top level is {type(obj).__name__}, not an object")
  if set(obj) != PLAN_KEYS:
    extra, missing = sorted(set(obj) - PLAN_KEYS), sorted(PLAN_KEYS - set(obj))
    raise PlanRejected(f"keys must be exactly {sorted(PLAN_KEYS)}; extra {extra[:3]!r}, missing {missing!r}")
  steps, reasoning = obj["actions"], obj["reasoning"]
  if not isinstance(steps, list):
    raise PlanRejected(f"'actions' is {type(steps).__name__}, not a list")
  if len(steps) != PLAN_STEPS:
    raise PlanRejected(f"'actions' has {len(steps)} steps, expected exactly {PLAN_STEPS}")
  actions = []
  for i, step in enumerate(steps):
    if not isinstance(step, str):
      raise PlanRejected(f"step {i} is {type(step).__name__}, not a command name")
    if step not in COMMAND_ACTIONS:
      raise PlanRejected(f"step {i} is {step[:40]!r}, not one of {list(COMMAND_ACTIONS)}")
    actions.append(COMMAND_ACTIONS[step])
  if not isinstance(reasoning, str):
    raise PlanRejected(f"'reasoning' is {type(reasoning).__name__}, not a string")
  if not reasoning.strip():
    raise PlanRejected("'reasoning' is empty")
  if len(reasoning) > MAX_REASONING_CHARS:
    raise PlanRejected(f"'reasoning' has {len(reasoning)} characters > {MAX_REASONING_CHARS}")
  try:
    reasoning.encode("utf-8")
  except UnicodeEncodeError:  # lone surrogates from \ud800-style escapes
    raise PlanRejected("'reasoning' is not valid Unicode") from None
  return ActionPlan(actions=tuple(actions), reasoning=reasoning)


def plan_to_json(actions: Sequence[int], reasoning: str) -> str:
  """The canonical answer text for a plan (used by the simulated provider and tests)."""
  return json.dumps({"actions": [ACTION_COMMANDS[int(a)] for a in actions], "reasoning": reasoning})


# --- prompts -----------------------------------------------------------------------------------------------

SYSTEM_FIELDS = frozenset({"plan_steps", "action_names"})
USER_FIELDS = frozenset({"step", "target", "subgoal_number", "num_subgoals", "subgoal_generation",
                         "terminal_generation", "recent_actions", "plan_steps"})


def _checked_template(text: str, allowed: frozenset, what: str) -> string.Template:
  template = string.Template(text)
  if not template.is_valid():
    raise ValueError(f"{what} prompt template has a malformed $placeholder (write $$ for a literal $)")
  unknown = set(template.get_identifiers()) - allowed
  if unknown:
    raise ValueError(f"{what} prompt template uses unknown fields {sorted(unknown)}; allowed: {sorted(allowed)}")
  return template


@dataclasses.dataclass(frozen=True)
class NavigationContext:
  """What the user prompt and the trigger need to know about the current control cycle."""
  step: int = 0
  target: str = ""
  subgoal_index: int = 0
  num_subgoals: int = 0
  subgoal_generation: int = 0
  terminal_generation: int = 0
  recent_actions: tuple[int, ...] = ()


class PromptTemplates:
  """The system prompt (fixed) and the user prompt (one per query), from editable string.Template files.

  Fields: system $plan_steps, $action_names; user $step, $target, $subgoal_number (1-based), $num_subgoals,
  $subgoal_generation, $terminal_generation, $recent_actions, $plan_steps. An unknown field is an error at
  construction, so a typo in an edited template fails at start-up rather than at the decision point.
  """

  def __init__(self, system: str | None = None, user: str | None = None):
    system = (PROMPTS_DIR / "system.txt").read_text() if system is None else system
    user = (PROMPTS_DIR / "user.txt").read_text() if user is None else user
    self.system_template = _checked_template(system, SYSTEM_FIELDS, "system")
    self.user_template = _checked_template(user, USER_FIELDS, "user")

  @classmethod
  def from_files(cls, system_path: str | pathlib.Path, user_path: str | pathlib.Path) -> PromptTemplates:
    return cls(pathlib.Path(system_path).read_text(), pathlib.Path(user_path).read_text())

  def system(self) -> str:
    return self.system_template.substitute(plan_steps=PLAN_STEPS, action_names=", ".join(COMMAND_ACTIONS))

  def user(self, ctx: NavigationContext) -> str:
    recent = ", ".join(ACTION_COMMANDS.get(int(a), Action(int(a)).name.capitalize()) for a in ctx.recent_actions)
    return self.user_template.substitute(
        step=int(ctx.step), target=ctx.target or "unknown", subgoal_number=int(ctx.subgoal_index) + 1,
        num_subgoals=int(ctx.num_subgoals), subgoal_generation=int(ctx.subgoal_generation),
        terminal_generation=int(ctx.terminal_generation), recent_actions=recent or "none",
        plan_steps=PLAN_STEPS)


# --- guidance ----------------------------------------------------------------------------------------------

@dataclasses.dataclass
class LLMResult:
  plan: ActionPlan | None
  reason: str                 # "ok" or why there is no plan
  latency_s: float            # wall time, or simulated time for a simulated-time provider
  attempts: int


class LLMGuidance:
  """Queries a provider at the decision point and validates its answer.

  Trigger: the LLM is consulted at the penultimate bifurcation of the route (paper), i.e. once the current
  subgoal lies in generation `terminal_generation - trigger_generation_offset` or deeper (offset 1: the
  subgoal is past the penultimate bifurcation while the scope is still choosing its lumen; offset 0: the
  last bifurcation). `>=` rather than `==` so a route whose subgoals skip that generation still triggers.
  The subgoal's generation comes from the plan, so the trigger needs no tracking of the scope itself.
  At most `max_queries` per trial (the paper's Table S1: one VLM call per trial); `reset()` starts a trial.
  """

  def __init__(self, provider: providers_lib.Provider, *, trigger_generation_offset: int = 1,
               timeout_s: float = 60.0, retries: int = 2, backoff_s: float = 1.0, max_queries: int = 1,
               templates: PromptTemplates | None = None):
    if trigger_generation_offset < 0:
      raise ValueError(f"trigger_generation_offset must be >= 0, got {trigger_generation_offset}")
    if timeout_s <= 0 or retries < 0 or backoff_s < 0 or max_queries < 0:
      raise ValueError(f"need timeout_s > 0, retries >= 0, backoff_s >= 0, max_queries >= 0; got "
                       f"{timeout_s}, {retries}, {backoff_s}, {max_queries}")
    self.provider = provider
    self.trigger_generation_offset = int(trigger_generation_offset)
    self.timeout_s, self.retries, self.backoff_s = float(timeout_s), int(retries), float(backoff_s)
    self.max_queries = int(max_queries)
    self.templates = templates or PromptTemplates()
    self.queries = 0

  def reset(self) -> None:
    self.queries = 0

  def should_query(self, ctx: NavigationContext) -> bool:
    """True once the current subgoal is past the decision bifurcation. A route without that bifurcation
    (the decision generation would be the trachea, e.g. an unknown terminal generation of 0) never queries."""
    if self.queries >= self.max_queries:
      return False
    decision_generation = int(ctx.terminal_generation) - self.trigger_generation_offset
    return decision_generation >= 1 and int(ctx.subgoal_generation) >= decision_generation

  def _redact(self, text: str) -> str:
    redact = getattr(self.provider, "redact", None)
    return redact(text) if callable(redact) else text

  def query(self, observation: np.ndarray, arrow_view: np.ndarray, ctx: NavigationContext, *,
            count: bool = True) -> LLMResult:
    """One guarded query: never raises on provider or answer errors; the result says why there is no plan.
    `count=False` when the caller has already counted it against `max_queries` (asynchronous use)."""
    images = [np.asarray(observation), np.asarray(arrow_view)]
    for name, im in zip(("observation", "arrow_view"), images):  # a caller bug: fail before any request
      if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
        raise ValueError(f"{name} must be RGB uint8 (H, W, 3), got {im.dtype} {im.shape}")
    self.queries += int(count)
    start = time.monotonic()
    system, user = self.templates.system(), self.templates.user(ctx)
    try:
      done = providers_lib.complete_with_retries(
          self.provider, system, user, images, timeout_s=self.timeout_s, retries=self.retries,
          backoff_s=self.backoff_s)
    except providers_lib.ProviderError as e:
      reason = self._redact(f"provider: {e}")
      logger.warning("LLM guidance failed after %d attempt(s): %s", e.attempts, reason)
      return LLMResult(None, reason, e.latency_s if e.latency_s is not None else time.monotonic() - start,
                       e.attempts)
    except Exception as e:  # noqa: BLE001 - a provider bug must not stop the control loop; no plan, no motion
      reason = self._redact(f"provider bug: {type(e).__name__}: {e}")
      logger.error("LLM provider raised unexpectedly: %s", reason)
      return LLMResult(None, reason, time.monotonic() - start, 1)
    try:
      plan = parse_plan(done.text)
    except PlanRejected as e:
      reason = self._redact(f"rejected: {e.reason}")
      logger.warning("LLM answer rejected (no motion): %s", reason)
      return LLMResult(None, reason, done.latency_s, done.attempts)
    logger.info("LLM plan %s in %.2f s (%d attempt(s)); reasoning: %r",
                [ACTION_COMMANDS[int(a)] for a in plan.actions], done.latency_s, done.attempts,
                self._redact(plan.reasoning[:200]))
    return LLMResult(plan, "ok", done.latency_s, done.attempts)
