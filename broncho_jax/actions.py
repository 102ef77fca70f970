"""The one action enum and the robot's step sizes, shared by every part of the project.

Order is fixed (docs/architecture.md, "Shared facts"): models emit logits in this order, datasets store these integers,
the runtime's serial protocol and the LLM schema map to these names.
"""
from __future__ import annotations

import enum

import numpy as np


class Action(enum.IntEnum):
  FORWARD = 0
  BACKWARD = 1
  LEFT = 2
  RIGHT = 3
  UP = 4
  DOWN = 5
  SWITCH = 6


NUM_ACTIONS = len(Action)
MOTION_ACTIONS = tuple(a for a in Action if a != Action.SWITCH)
BEND_ACTIONS = (Action.LEFT, Action.RIGHT, Action.UP, Action.DOWN)
TRANSLATION_ACTIONS = (Action.FORWARD, Action.BACKWARD)

# Robot step sizes (paper Table S2): millimetres and degrees at every public interface.
TRANSLATION_STEP_MM = 2.0
BEND_STEP_DEG = 9.0
BENDING_RANGE_DEG = (-210.0, 130.0)
ROTATION_STEP_DEG = 5.0
DEFAULT_DWELL_S = 3.0
SCOPE_DIAMETER_MM = 4.2

# Pairs that are never acceptable together (the offline benchmark's "diametrically opposed").
OPPOSED = {
    Action.FORWARD: Action.BACKWARD, Action.BACKWARD: Action.FORWARD,
    Action.LEFT: Action.RIGHT, Action.RIGHT: Action.LEFT,
    Action.UP: Action.DOWN, Action.DOWN: Action.UP,
}

# Capitalised names as the LLM guidance schema and the paper's prompts spell them.
_BY_NAME = {a.name.lower(): a for a in Action}


def parse_action(value: int | str | Action) -> Action:
  """Returns the Action for an int, an Action or a name ('Forward', 'left', ...); raises ValueError otherwise."""
  if isinstance(value, Action):
    return value
  if isinstance(value, (bool, np.bool_)):
    raise ValueError(f"unknown action {value!r}: booleans are not actions")
  if isinstance(value, (int, np.integer)):
    if 0 <= int(value) < NUM_ACTIONS:
      return Action(int(value))
    raise ValueError(f"unknown action index {int(value)}; valid: 0..{NUM_ACTIONS - 1} ({action_names()})")
  if isinstance(value, str):
    key = value.strip().lower()
    if key in _BY_NAME:
      return _BY_NAME[key]
    raise ValueError(f"unknown action name {value!r}; valid: {action_names()}")
  raise ValueError(f"unknown action {value!r} of type {type(value).__name__}")


def action_names() -> list[str]:
  return [a.name.lower() for a in Action]


def acceptable_mask(actions) -> np.ndarray:
  """Boolean vector of length NUM_ACTIONS with True at each given action."""
  mask = np.zeros(NUM_ACTIONS, dtype=bool)
  for a in actions:
    mask[int(parse_action(a))] = True
  return mask


def has_opposed_pair(mask) -> bool:
  mask = np.asarray(mask, dtype=bool)
  return any(mask[int(a)] and mask[int(b)] for a, b in OPPOSED.items())
