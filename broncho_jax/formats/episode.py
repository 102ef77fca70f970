"""The step schema's numpy half: one layout for simulator demonstrations, recorded runtime sessions and
exploration triplets, and the one validator of it (docs/architecture.md, "Episode schema").

Field names: observation/image, observation/goal, observation/pose, action, acceptable, is_first, is_last,
plus per-step generation, subgoal index and contact, and per-episode metadata repeated per step. Images are
uint8 HxWx3 at the model's frame size (constants.FRAME_SHAPE). The TFDS features of the same records, and
the storage layout, are in data_pipeline/schema.py (training side only: the runtime never imports tfds).
"""
from __future__ import annotations

from typing import Any, Iterator

import numpy as np

from broncho_jax.actions import NUM_ACTIONS, OPPOSED
from broncho_jax.constants import FRAME_SHAPE

IMAGE_SHAPE = FRAME_SHAPE
SCHEMA_VERSION = "1.0.0"

# Numpy layout of one generated episode (every array has the step axis first, length T).
EPISODE_STEP_FIELDS: dict[str, tuple[tuple[int, ...], Any]] = {
    "observation/image": (IMAGE_SHAPE, np.uint8),
    "observation/goal": (IMAGE_SHAPE, np.uint8),
    "observation/pose": ((7,), np.float32),        # position mm (3) + quaternion w, x, y, z (4)
    "action": ((), np.int64),                       # expert label (what the policy must learn)
    "executed_action": ((), np.int64),              # what the robot did (differs on perturbed steps)
    "acceptable": ((NUM_ACTIONS,), np.bool_),
    "is_first": ((), np.bool_),
    "is_last": ((), np.bool_),
    "generation": ((), np.int64),
    "subgoal_index": ((), np.int64),
    "contact": ((), np.bool_),
}
EPISODE_META_FIELDS = ("domain", "tree_id", "target", "trajectory_id", "source")

# ------------------------------------------------------------------------------------------ exploration triplets
# The style-transfer paradigm's records: (pre-action real frame, post-action real frame, executed action),
# one exploration rollout per episode, with the same episode metadata and episode table as the step schema
# (so the grain pipeline splits them by sequence too). `acceptable` is the set toward the post-action pose
# (`oracle.pose_goal_acceptable`): it contains the action whenever the action visibly moved the tip; a move
# the wall blocked completely leaves post == pre, whose set is {switch}.
TRIPLET_STEP_FIELDS: dict[str, tuple[tuple[int, ...], Any]] = {
    "pre/image": (IMAGE_SHAPE, np.uint8),
    "post/image": (IMAGE_SHAPE, np.uint8),
    "pre/pose": ((7,), np.float32),
    "post/pose": ((7,), np.float32),
    "action": ((), np.int64),                       # the executed exploratory action
    "acceptable": ((NUM_ACTIONS,), np.bool_),
    "contact": ((), np.bool_),                      # the wall blocked or deflected the motion
    "limited": ((), np.bool_),                      # a bend was refused at the bending-range limit
    "generation": ((), np.int64),                   # of the branch holding the tip before the action
    "is_first": ((), np.bool_),
    "is_last": ((), np.bool_),
}


def _validate(ep: dict[str, Any], fields: dict[str, tuple[tuple[int, ...], Any]], where: str) -> int:
  """The checks every record family shares: fields present with their per-step shapes and dtypes (any integer
  width for integer fields), one step count, actions in range, is_first/is_last on the ends only, string
  metadata. Returns the step count T."""
  lengths = set()
  for name, (shape, dtype) in fields.items():
    if name not in ep:
      raise ValueError(f"{where}: missing field {name!r}")
    arr = np.asarray(ep[name])
    if arr.shape[1:] != shape:
      raise ValueError(f"{where}: field {name!r} has per-step shape {arr.shape[1:]}, expected {shape}")
    same_kind = np.issubdtype(arr.dtype, np.integer) and np.issubdtype(np.dtype(dtype), np.integer)
    if np.dtype(arr.dtype) != np.dtype(dtype) and not same_kind:
      raise ValueError(f"{where}: field {name!r} has dtype {arr.dtype}, expected {np.dtype(dtype)}")
    lengths.add(arr.shape[0])
  if len(lengths) != 1:
    raise ValueError(f"{where}: fields have different step counts {sorted(lengths)}")
  (t,) = lengths
  if t == 0:
    raise ValueError(f"{where}: empty episode")
  acts = np.asarray(ep["action"])
  if acts.min() < 0 or acts.max() >= NUM_ACTIONS:
    raise ValueError(f"{where}: action outside 0..{NUM_ACTIONS - 1}")
  first, last = np.asarray(ep["is_first"], bool), np.asarray(ep["is_last"], bool)
  if not (first[0] and last[-1]) or first[1:].any() or last[:-1].any():
    raise ValueError(f"{where}: is_first/is_last must mark exactly the first and last step")
  for name in EPISODE_META_FIELDS:
    if not isinstance(ep.get(name), str):
      raise ValueError(f"{where}: metadata {name!r} must be a string")
  return t


def validate_episode(ep: dict[str, Any], where: str = "episode") -> int:
  """Checks one numpy episode against the step schema; returns its length T. Raises ValueError naming the field."""
  t = _validate(ep, EPISODE_STEP_FIELDS, where)
  acts, acc = np.asarray(ep["action"]), np.asarray(ep["acceptable"])
  if not acc[np.arange(t), acts].all():
    raise ValueError(f"{where}: an expert action is not in its acceptable set")
  return t


def validate_triplets(ep: dict[str, Any], where: str = "triplets") -> int:
  """Checks one numpy exploration episode against the triplet schema; returns its length T."""
  t = _validate(ep, TRIPLET_STEP_FIELDS, where)
  check_acceptable_sets(ep["acceptable"], where)
  return t


def check_acceptable_sets(acceptable, where: str) -> None:
  """The benchmark's labelling rule: every set has 1-4 actions and no diametrically opposed pair."""
  acc = np.asarray(acceptable, bool)
  sizes = acc.sum(-1)
  bad = np.flatnonzero((sizes < 1) | (sizes > 4))
  if bad.size:
    raise ValueError(f"{where}: step {bad[0]} has an acceptable set of {sizes[bad[0]]} actions (must be 1-4)")
  for a, b in OPPOSED.items():
    both = np.flatnonzero(acc[:, int(a)] & acc[:, int(b)])
    if both.size:
      raise ValueError(f"{where}: step {both[0]} accepts both {a.name.lower()} and {b.name.lower()}")


def iter_episodes(records, episodes_table) -> Iterator[dict[str, Any]]:
  """Nested RLDS-style episodes ({metadata..., "steps": [step dicts]}) from a flat step source."""
  for row in episodes_table:
    steps = [records[i] for i in range(row["start"], row["start"] + row["length"])]
    yield {**{k: row[k] for k in row if k not in ("start", "length")}, "steps": steps}


def make_episode(image, goal, action, *, executed_action=None, acceptable=None, pose=None, generation=None,
                 subgoal_index=None, contact=None, domain: str = "phantom", tree_id: str = "tree0",
                 target: str = "RB1", trajectory_id: str = "traj0", source: str = "test") -> dict[str, Any]:
  """A schema-valid numpy episode from its frames and labels, every other field defaulted: the one builder of
  made-up episodes for benchmarks and tests. `acceptable` defaults to {action}; `executed_action` to the
  label; poses to zeros; generation, subgoal index and contact to zeros."""
  action = np.asarray(action, np.int64)
  t = len(action)
  if acceptable is None:
    acceptable = np.zeros((t, NUM_ACTIONS), bool)
    acceptable[np.arange(t), action] = True
  first, last = np.zeros(t, bool), np.zeros(t, bool)
  first[0], last[-1] = True, True
  zeros = np.zeros(t, np.int64)
  ep = {"observation/image": np.asarray(image, np.uint8), "observation/goal": np.asarray(goal, np.uint8),
        "observation/pose": np.zeros((t, 7), np.float32) if pose is None else np.asarray(pose, np.float32),
        "action": action, "executed_action": action if executed_action is None else np.asarray(executed_action),
        "acceptable": np.asarray(acceptable, bool), "is_first": first, "is_last": last,
        "generation": zeros if generation is None else np.asarray(generation),
        "subgoal_index": zeros if subgoal_index is None else np.asarray(subgoal_index),
        "contact": np.zeros(t, bool) if contact is None else np.asarray(contact, bool),
        "domain": domain, "tree_id": tree_id, "target": target, "trajectory_id": trajectory_id, "source": source}
  validate_episode(ep, where=f"made-up episode {trajectory_id}")
  return ep
