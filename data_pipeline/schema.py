"""The one step schema shared by simulator demonstrations, recorded runtime sessions and exploration.

Storage layout: RLDS fields, flattened to one record per step and written in episode order (the builders
set `disable_shuffling`), so that record i-1 is the previous step of record i within an episode. That gives
random access to any step and to any window of consecutive steps (observation history for the reactive
agent, (h+1 context, K future) windows for the world model) without decoding whole episodes; the episode
table in the dataset metadata (`episodes`: id, start record, length, domain, tree id, target, trajectory
id) recovers the RLDS nesting, and `iter_episodes` rebuilds nested episodes for anyone who wants them.

Field names (DESIGN.md): observation/image, observation/goal, observation/pose, action, acceptable,
is_first, is_last, plus per-step generation and subgoal index and per-episode metadata repeated per step.
Images are uint8 HxWx3 at 64x85, stored as PNG.
"""
from __future__ import annotations

from typing import Any, Iterator

import numpy as np

from broncho_jax.actions import NUM_ACTIONS
from broncho_jax.sim.camera import MODEL_HEIGHT, MODEL_WIDTH

IMAGE_SHAPE = (MODEL_HEIGHT, MODEL_WIDTH, 3)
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


def tfds_features():
  """The TFDS FeaturesDict of one step record (imported lazily: the runtime never needs tfds)."""
  import tensorflow_datasets as tfds
  feats = {
      "observation": tfds.features.FeaturesDict({
          "image": tfds.features.Image(shape=IMAGE_SHAPE, encoding_format="png"),
          "goal": tfds.features.Image(shape=IMAGE_SHAPE, encoding_format="png"),
          "pose": tfds.features.Tensor(shape=(7,), dtype=np.float32),
      }),
      "action": tfds.features.Scalar(dtype=np.int64),
      "executed_action": tfds.features.Scalar(dtype=np.int64),
      "acceptable": tfds.features.Tensor(shape=(NUM_ACTIONS,), dtype=np.bool_),
      "is_first": tfds.features.Scalar(dtype=np.bool_),
      "is_last": tfds.features.Scalar(dtype=np.bool_),
      "generation": tfds.features.Scalar(dtype=np.int64),
      "subgoal_index": tfds.features.Scalar(dtype=np.int64),
      "contact": tfds.features.Scalar(dtype=np.bool_),
      "episode_id": tfds.features.Scalar(dtype=np.int64),
      "step_index": tfds.features.Scalar(dtype=np.int64),
  }
  for name in EPISODE_META_FIELDS:
    feats[name] = tfds.features.Text()
  return tfds.features.FeaturesDict(feats)


def validate_episode(ep: dict[str, Any], where: str = "episode") -> int:
  """Checks one numpy episode against the schema; returns its length T. Raises ValueError naming the field."""
  lengths = set()
  for name, (shape, dtype) in EPISODE_STEP_FIELDS.items():
    if name not in ep:
      raise ValueError(f"{where}: missing field {name!r}")
    arr = np.asarray(ep[name])
    if arr.shape[1:] != shape:
      raise ValueError(f"{where}: field {name!r} has per-step shape {arr.shape[1:]}, expected {shape}")
    if np.dtype(arr.dtype) != np.dtype(dtype) and not (np.issubdtype(arr.dtype, np.integer)
                                                        and np.issubdtype(np.dtype(dtype), np.integer)):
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
  acc = np.asarray(ep["acceptable"])
  if not acc[np.arange(t), acts].all():
    raise ValueError(f"{where}: an expert action is not in its acceptable set")
  if not (ep["is_first"][0] and ep["is_last"][-1]) or ep["is_first"][1:].any() or ep["is_last"][:-1].any():
    raise ValueError(f"{where}: is_first/is_last must mark exactly the first and last step")
  for name in EPISODE_META_FIELDS:
    if not isinstance(ep.get(name), str):
      raise ValueError(f"{where}: metadata {name!r} must be a string")
  return t


def iter_episodes(records, episodes_table) -> Iterator[dict[str, Any]]:
  """Nested RLDS-style episodes ({metadata..., "steps": [step dicts]}) from a flat step source."""
  for row in episodes_table:
    steps = [records[i] for i in range(row["start"], row["start"] + row["length"])]
    yield {**{k: row[k] for k in row if k not in ("start", "length")}, "steps": steps}
