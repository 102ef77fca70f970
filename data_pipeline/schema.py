"""The one step schema shared by simulator demonstrations, recorded runtime sessions and exploration.

Storage layout: RLDS fields, flattened to one record per step and written in episode order (the builders
set `disable_shuffling`), so that record i-1 is the previous step of record i within an episode. That gives
random access to any step and to any window of consecutive steps (observation history for the reactive
agent, (h+1 context, K future) windows for the world model) without decoding whole episodes; the episode
table in the dataset metadata (`episodes`: id, start record, length, domain, tree id, target, trajectory
id) recovers the RLDS nesting, and `iter_episodes` rebuilds nested episodes for anyone who wants them.

Field names (docs/architecture.md): observation/image, observation/goal, observation/pose, action, acceptable,
is_first, is_last, plus per-step generation and subgoal index and per-episode metadata repeated per step.
Images are uint8 HxWx3 at 64x85, stored as PNG.
"""
from __future__ import annotations

import numpy as np

from broncho_jax.actions import NUM_ACTIONS
# The numpy half of the schema (field layouts, the validator) lives in the rank-0 formats package, which the
# runtime's recorder shares; re-exported here for the builders.
from broncho_jax.formats.episode import (EPISODE_META_FIELDS, EPISODE_STEP_FIELDS, IMAGE_SHAPE,  # noqa: F401
                                         SCHEMA_VERSION, TRIPLET_STEP_FIELDS, check_acceptable_sets,
                                         iter_episodes, validate_episode, validate_triplets)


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


def tfds_triplet_features():
  """The TFDS FeaturesDict of one exploration-triplet record."""
  import tensorflow_datasets as tfds
  return _record_features(tfds, {"pre": ("image", "pose"), "post": ("image", "pose"),
                                 "limited": tfds.features.Scalar(dtype=np.bool_)})
