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


def _record_features(tfds, specific: dict):
  """A FeaturesDict of `specific` (tuples name nested image/pose groups) plus the fields every record family
  shares (label, acceptable set, flags, ids, metadata)."""
  def group(names):  # a nested dict of PNG images ("image", "goal") and 7-d poses ("pose")
    return tfds.features.FeaturesDict({
        n: tfds.features.Tensor(shape=(7,), dtype=np.float32) if n == "pose"
        else tfds.features.Image(shape=IMAGE_SHAPE, encoding_format="png") for n in names})

  feats = {
      **{k: group(v) if isinstance(v, tuple) else v for k, v in specific.items()},
      "action": tfds.features.Scalar(dtype=np.int64),
      "acceptable": tfds.features.Tensor(shape=(NUM_ACTIONS,), dtype=np.bool_),
      "contact": tfds.features.Scalar(dtype=np.bool_),
      "generation": tfds.features.Scalar(dtype=np.int64),
      "is_first": tfds.features.Scalar(dtype=np.bool_),
      "is_last": tfds.features.Scalar(dtype=np.bool_),
      "episode_id": tfds.features.Scalar(dtype=np.int64),
      "step_index": tfds.features.Scalar(dtype=np.int64),
  }
  for name in EPISODE_META_FIELDS:
    feats[name] = tfds.features.Text()
  return tfds.features.FeaturesDict(feats)


def tfds_features():
  """The TFDS FeaturesDict of one step record (imported lazily: the runtime never needs tfds)."""
  import tensorflow_datasets as tfds
  return _record_features(tfds, {
      "observation": ("image", "goal", "pose"),
      "executed_action": tfds.features.Scalar(dtype=np.int64),
      "subgoal_index": tfds.features.Scalar(dtype=np.int64),
  })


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


def tfds_triplet_features():
  """The TFDS FeaturesDict of one exploration-triplet record."""
  import tensorflow_datasets as tfds
  return _record_features(tfds, {"pre": ("image", "pose"), "post": ("image", "pose"),
                                 "limited": tfds.features.Scalar(dtype=np.bool_)})


def check_acceptable_sets(acceptable, where: str) -> None:
  """The benchmark's labelling rule: every set has 1-4 actions and no diametrically opposed pair."""
  from broncho_jax.actions import OPPOSED
  acc = np.asarray(acceptable, bool)
  sizes = acc.sum(-1)
  bad = np.flatnonzero((sizes < 1) | (sizes > 4))
  if bad.size:
    raise ValueError(f"{where}: step {bad[0]} has an acceptable set of {sizes[bad[0]]} actions (must be 1-4)")
  for a, b in OPPOSED.items():
    both = np.flatnonzero(acc[:, int(a)] & acc[:, int(b)])
    if both.size:
      raise ValueError(f"{where}: step {both[0]} accepts both {a.name.lower()} and {b.name.lower()}")


def validate_triplets(ep: dict[str, Any], where: str = "triplets") -> int:
  """Checks one numpy exploration episode against the triplet schema; returns its length T."""
  lengths = set()
  for name, (shape, dtype) in TRIPLET_STEP_FIELDS.items():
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
  check_acceptable_sets(ep["acceptable"], where)
  if not (ep["is_first"][0] and ep["is_last"][-1]) or ep["is_first"][1:].any() or ep["is_last"][:-1].any():
    raise ValueError(f"{where}: is_first/is_last must mark exactly the first and last step")
  for name in EPISODE_META_FIELDS:
    if not isinstance(ep.get(name), str):
      raise ValueError(f"{where}: metadata {name!r} must be a string")
  return t
