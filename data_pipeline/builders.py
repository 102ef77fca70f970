"""The TFDS dataset families: demonstrations, exploration triplets, offline benchmark, user episodes.

Each is a `GeneratorBasedBuilder` written to array_record and read back with `tfds_io.open_step_dataset`
(flat records in episode order plus the episode table in the metadata). The episodes themselves come from
the config's `episodes_fn` (`build.py` feeds them from generation shards or a recorded directory), so a
builder only fixes the family's name, features and docstring (which TFDS stores as the description).
Config names are `<stem>-scale<s>-seed<n>` (see `corpus.config_name`) or `<dir>-<fingerprint>` for user data.
"""
from __future__ import annotations

from typing import Any, Iterator

import numpy as np

from broncho_jax.configs.datasets import BUILDER_NAMES
from data_pipeline import schema, tfds_io


class Demonstrations(tfds_io.StepDatasetBuilder, skip_registration=True):
  """Expert demonstrations in the simulated airway world, one episode per planned trajectory.

  Configs: `phantom` (the default phantom, seed 0), `exvivo` (porcine trees 110+, tissue look, mucus, blood,
  bubbles), `invivo` (porcine trees 202+, respiration, specular, mucus, blood, bubbles) and `realgoal`
  (phantom flights whose goal is a real-style frame of the subgoal pose). Each step: real observation,
  goal view of the active subgoal, pose, expert action (DAgger-style on perturbed steps, where
  `executed_action` is the random motion the robot made), the oracle's acceptable set, generation,
  subgoal index, contact. Flights start off-centre and tilted, and random bursts perturb them, so the
  expert's recoveries are in the data and the state distribution is wider than one path per target.
  """
  name = BUILDER_NAMES["demonstrations"]


class OfflineBenchmark(tfds_io.StepDatasetBuilder, skip_registration=True):
  """Offline benchmark pairs: (real observation, virtual subgoal) with their 1-4 acceptable actions.

  Configs: `phantom_heldout` (the separate phantom, seed 1000, never used for training) and
  `invivo_heldout` (porcine trees 200-201 with the in vivo look and respiration). States come from
  strongly perturbed expert flights, so many pairs sit off the expert's path. Every acceptable set has
  1-4 members and no diametrically opposed pair (checked when generated); `action` is the expert's
  single label, `acceptable` the benchmark's ground truth (a prediction in the set is correct).
  """
  name = BUILDER_NAMES["benchmark"]


class UserEpisodes(tfds_io.StepDatasetBuilder, skip_registration=True):
  """Recorded episodes (teleoperated demonstrations or runtime sessions) from a user's directory.

  The directory layout is docs/recorded_format.md, the one the runtime's recorder writes; frames of any
  size are resized to the model input (64x85). Steps without a recorded acceptable set accept only the
  recorded action; unknown poses are NaN and unknown generations -1.
  """
  name = BUILDER_NAMES["user"]


def triplet_records(ep: dict[str, Any], episode_id: int) -> Iterator[dict[str, Any]]:
  """The flat records of one exploration episode (images as PNG bytes)."""
  t = schema.validate_triplets(ep, where=f"exploration episode {episode_id}")
  for i in range(t):
    yield {
        "pre": {"image": tfds_io.encode_png(ep["pre/image"][i]),
                "pose": np.asarray(ep["pre/pose"][i], np.float32)},
        "post": {"image": tfds_io.encode_png(ep["post/image"][i]),
                 "pose": np.asarray(ep["post/pose"][i], np.float32)},
        "action": int(ep["action"][i]), "acceptable": np.asarray(ep["acceptable"][i], np.bool_),
        "contact": bool(ep["contact"][i]), "limited": bool(ep["limited"][i]),
        "generation": int(ep["generation"][i]), "is_first": bool(ep["is_first"][i]),
        "is_last": bool(ep["is_last"][i]), "episode_id": int(episode_id), "step_index": i,
        **{k: ep[k] for k in schema.EPISODE_META_FIELDS},
    }


class ExplorationTriplets(tfds_io.StepDatasetBuilder, skip_registration=True):
  """Exploration triplets: (pre-action real frame, post-action real frame, executed action).

  The paper's style-transfer paradigm: randomized exploratory manoeuvres in the phantom with multi-axis
  articulations and wall contacts; a later CycleGAN stage maps each post-action frame into the virtual
  domain to make a synthetic (observation, virtual goal, action) instance. One rollout per episode, in
  order (the post frame of record i is the pre frame of record i+1). `acceptable` is the set of actions
  toward the post-action pose; it contains the action unless the wall blocked the motion completely.
  """
  name = BUILDER_NAMES["exploration"]

  def _features(self):
    return schema.tfds_triplet_features()

  def _records(self, ep, episode_id):
    return triplet_records(ep, episode_id)


BUILDERS = {"demonstrations": Demonstrations, "exploration": ExplorationTriplets, "benchmark": OfflineBenchmark,
            "user": UserEpisodes}
