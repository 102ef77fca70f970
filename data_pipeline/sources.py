"""Random-access training examples over one flat step dataset (grain `RandomAccessDataSource` protocol).

A step dataset (`tfds_io`) stores one record per step in episode order, so the observation history of step s
is records s-P..s of the same episode and a world-model window is a run of consecutive records: both are
plain index arithmetic over the episode table, with no episode ever decoded whole.

Splits are sequence-level: every step of a trajectory (the episode table's `trajectory_id`, which groups
e.g. the expert flight and its perturbed re-flights to one target) lands on the same side, decided by a
stable hash. A per-step split would leak near-duplicate frames from train into validation. A goal-relabelled
copy of a flight (relabel.py) has its own trajectory id but the flight's very frames, so it splits by its
`parent_trajectory` (`split_key`): every copy lands on its parent's side.

Records are read as raw tf.Example bytes and only the fields an example needs are parsed; PNGs are decoded
here with OpenCV (an example needs the goal of one step only), so a corrupt record surfaces as our own error
naming the dataset and the record index.
"""
from __future__ import annotations

import abc
import dataclasses
import hashlib
from typing import Any, Sequence

import cv2
import numpy as np

from broncho_jax.actions import NUM_ACTIONS, Action
from broncho_jax.sim import pose as pose_lib
from broncho_jax.sim.appearance import DOMAINS
from data_pipeline import tfds_io

DOMAIN_IDS = {name: i for i, name in enumerate(DOMAINS)}
SPLITS = ("train", "val", "all")


class CorruptRecordError(ValueError):
  """A record that cannot be read or decoded, or that breaks the episode-order layout."""


def trajectory_in_val(trajectory_id: str, val_fraction: float, salt: str = "") -> bool:
  """Stable (process- and platform-independent, unlike `hash`) assignment of a trajectory to validation."""
  digest = hashlib.sha256(f"{salt}/{trajectory_id}".encode()).digest()
  return int.from_bytes(digest[:8], "big") / 2.0**64 < val_fraction


_RELABEL_SUFFIX = "/relabel-"


def split_key(row: dict) -> str:
  """The identity an episode-table row is split by: its parent flight's trajectory for a relabelled copy,
  else its own trajectory id."""
  parent = row.get("parent_trajectory")
  if parent:
    return _text(parent)
  trajectory = _text(row["trajectory_id"])
  # Tables written before copies carried `parent_trajectory`: their ids are "<parent>/relabel-<kind>".
  if _text(row.get("source", "")) == "expert_relabel" and _RELABEL_SUFFIX in trajectory:
    return trajectory.rsplit(_RELABEL_SUFFIX, 1)[0]
  return trajectory


def _text(value) -> str:
  return value.decode() if isinstance(value, bytes) else str(value)


def split_episodes(table: Sequence[dict], split: str, val_fraction: float, salt: str = "") -> list[dict]:
  """The rows of the episode table on one side of the trajectory split ("all" keeps every row)."""
  if split not in SPLITS:
    raise ValueError(f"unknown split {split!r}; valid: {SPLITS}")
  if not 0.0 <= val_fraction <= 1.0:
    raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
  if split == "all":
    return list(table)
  want_val = split == "val"
  return [r for r in table if trajectory_in_val(split_key(r), val_fraction, salt) == want_val]


def decode_png(data: bytes) -> np.ndarray:
  """RGB uint8 image from PNG bytes; raises ValueError when the bytes do not decode."""
  image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
  if image is None:
    raise ValueError("bytes are not a decodable PNG")
  return image[..., ::-1]  # OpenCV decodes to BGR


# tf.Example keys of the step schema this reader parses (TFDS flattens nested features with "/").
_INT_KEYS = ("action", "executed_action", "generation", "episode_id", "step_index")
_IMAGE_KEYS = ("observation/image", "observation/goal")


class _StepReader:
  """Raw step records of one dataset, parsed lazily. Pickles as its path so spawned workers reopen files.

  TFDS's own numpy decoding of a record costs ~0.4 ms in Python (it builds every field, pose and text
  included); an example needs a few fields of P+1 records, so we take the raw tf.Example bytes
  (`DeserializeMethod.RAW_BYTES`, a supported TFDS mode) and read just those fields from the proto (~15 us).
  """

  def __init__(self, path: str):
    self.path = path
    self._records, self.table = self._open()
    if len(self._records):
      self.fields(0)  # fail at construction, not mid-training, if the layout is not the step schema

  def _open(self):
    import tensorflow_datasets as tfds  # lazily: only dataset readers need tfds
    source, table = tfds_io.open_step_dataset(self.path)
    return dataclasses.replace(source, deserialize_method=tfds.decode.DeserializeMethod.RAW_BYTES), table

  def __getstate__(self):
    return {"path": self.path, "table": self.table}

  def __setstate__(self, state):
    self.path, self.table = state["path"], state["table"]
    self._records = None

  def fields(self, index: int):
    """The tf.Example feature map of record `index`."""
    from tensorflow_datasets.proto import tf_example_pb2
    if self._records is None:
      self._records, _ = self._open()
    try:
      feature_map = tf_example_pb2.Example.FromString(self._records[int(index)]).features.feature
    except Exception as e:  # array_record / proto errors carry no dataset name: add it
      raise CorruptRecordError(f"{self.path}: record {index}: unreadable ({type(e).__name__}: {e})") from e
    missing = [k for k in _INT_KEYS + _IMAGE_KEYS + ("acceptable",) if k not in feature_map]
    if missing:
      raise CorruptRecordError(f"{self.path}: record {index}: not a step-schema record (missing {missing})")
    return feature_map

  def record(self, index: int, episode: dict) -> dict[str, Any]:
    """The fields an example needs from record `index` of `episode` (a table row), checked against the
    episode-order layout; images stay PNG bytes until `image()`."""
    fm = self.fields(index)
    try:
      rec = {k: int(fm[k].int64_list.value[0]) for k in _INT_KEYS}
      rec.update({k: fm[k].bytes_list.value[0] for k in _IMAGE_KEYS})
    except IndexError as e:  # a field present but empty, or of another kind
      raise CorruptRecordError(f"{self.path}: record {index}: malformed scalar or image field") from e
    rec["acceptable"] = np.asarray(fm["acceptable"].int64_list.value, np.int64).astype(np.bool_)
    if rec["acceptable"].shape != (NUM_ACTIONS,):
      raise CorruptRecordError(f"{self.path}: record {index}: acceptable has {rec['acceptable'].size} entries, "
                               f"expected {NUM_ACTIONS}")
    step = int(index) - int(episode["start"])
    if rec["episode_id"] != int(episode["episode_id"]) or rec["step_index"] != step:
      raise CorruptRecordError(
          f"{self.path}: record {index}: holds episode {rec['episode_id']} step {rec['step_index']}, but the "
          f"episode table puts episode {episode['episode_id']} step {step} there (records out of episode order)")
    return rec

  def aux_fields(self, index: int) -> tuple[int, int, np.ndarray]:
    """(action, subgoal_index, pose (7,)) of record `index`: what the auxiliary targets are derived from."""
    fm = self.fields(index)
    try:
      pose = np.asarray(fm["observation/pose"].float_list.value, np.float32)
      return int(fm["action"].int64_list.value[0]), int(fm["subgoal_index"].int64_list.value[0]), pose
    except (IndexError, KeyError) as e:
      raise CorruptRecordError(f"{self.path}: record {index}: no subgoal_index/pose for auxiliary targets") from e

  def image(self, rec: dict, key: str, index: int) -> np.ndarray:
    try:
      return decode_png(rec[key])
    except ValueError as e:
      raise CorruptRecordError(f"{self.path}: record {index}: field {key}: {e}") from e


class _EpisodeIndexed(abc.ABC):
  """Shared base: the episodes of one split and a flat list of example anchors (record indices)."""

  def __init__(self, path: str, split: str, val_fraction: float, split_salt: str):
    self.path = path
    self._reader = _StepReader(path)
    self.episodes = split_episodes(self._reader.table, split, val_fraction, split_salt)
    anchors, owners = [], []
    for e, row in enumerate(self.episodes):
      first, count = self._anchor_range(int(row["length"]))
      anchors.append(int(row["start"]) + np.arange(first, first + count))
      owners.append(np.full(max(count, 0), e))
    self._anchors = np.concatenate(anchors).astype(np.int64) if anchors else np.zeros(0, np.int64)
    self._owner = np.concatenate(owners).astype(np.int64) if owners else np.zeros(0, np.int64)

  @abc.abstractmethod
  def _anchor_range(self, length: int) -> tuple[int, int]:
    """(first step, number of examples) an episode of `length` steps contributes."""

  def __len__(self) -> int:
    return len(self._anchors)

  def record_index(self, i: int) -> int:
    """Flat record index of example i (its current step / last context frame)."""
    return int(self._anchors[i])

  def _locate(self, i: int) -> tuple[int, dict]:
    if not 0 <= i < len(self):
      raise IndexError(f"{self.path}: example {i} outside 0..{len(self) - 1}")
    return int(self._anchors[i]), self.episodes[int(self._owner[i])]

  def _domain_id(self, episode: dict) -> np.int32:
    domain = episode["domain"].decode() if isinstance(episode["domain"], bytes) else str(episode["domain"])
    if domain not in DOMAIN_IDS:
      raise CorruptRecordError(f"{self.path}: episode {episode['episode_id']}: unknown domain {domain!r}")
    return np.int32(DOMAIN_IDS[domain])


# ------------------------------------------------------------------------------------------ auxiliary targets
# What the simulator records for free beside the label: steps to the subgoal, and the subgoal's pose seen from
# the frame (StepSource(aux=True); the reactive task's auxiliary heads).
#
# Why: the reactive agent's only target is one of 7 actions, and its goal image is needed only at switches and
# bifurcations, so cross-entropy alone lets it fly by the frame (issue #20: shuffled goals cost it 2 points of
# accuracy). ViNT trains a temporal-distance head beside its actions for exactly this: predicting how far the goal
# is cannot be done without comparing frame and goal. Both targets come from fields every built step dataset
# already holds (action, subgoal_index, observation/pose, the episode table): no rebuild.
#
# Where the subgoal "is". The planner's subgoal poses are not stored, but the expert's label says when a subgoal's
# view is reached: it labels SWITCH there (sim/oracle.py). So, within the maximal run of equal `subgoal_index` that
# holds step s, the subgoal is reached at the first step t >= s labelled SWITCH; then
# - distance(s) = t - s control steps (ViNT's temporal distance; 0 at the switch and at missed-switch overshoots,
#   which are labelled switch too);
# - pose(s) = the pose of step t in the camera frame of step s: translation R_s^T (p_t - p_s) in mm and the
#   rotation vector of R_s^T R_t in radians (OpenCV camera: x right, y down, z forward; sim/pose.py).
# A run with no SWITCH after s (the last subgoal, cut at the episode's end; a goal-relabelled segment that leaves
# the other route before its subgoal) has no target there: `valid` is False and the loss skips the row. The same
# rule holds for relabelled copies (their labels are the oracle's toward the relabelled goal), so every target
# agrees with the action label of its own instance.
#
# Flips (augment.py) mirror the frames, so the pose target is mirrored with them (`flip_pose`); the small affine
# jitter of the observations is not undone (a few pixels and degrees, below what the heads resolve).
POSE_DIMS = 6                 # translation (3, mm) + rotation vector (3, rad)


def rotation_vectors(r: np.ndarray) -> np.ndarray:
  """(N, 3, 3) rotations -> (N, 3) axis * angle (rad). Relative rotations here stay far below pi (a subgoal is
  a few bends away), so the log map's plain formula is used, with its small-angle limit."""
  cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
  angle = np.arccos(cos)
  axis = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], -1)
  sin = np.sin(angle)
  factor = np.where(sin > 1e-6, angle / (2.0 * np.where(sin > 1e-6, sin, 1.0)), 0.5)   # theta/(2 sin): ->1/2
  return axis * factor[:, None]


def relative_poses(pose_from: np.ndarray, pose_to: np.ndarray) -> np.ndarray:
  """(N, 7) poses (position mm, quaternion wxyz) -> (N, 6): `pose_to` in the camera frame of `pose_from`."""
  r_from, r_to = pose_lib.matrix_from_quat(pose_from[:, 3:]), pose_lib.matrix_from_quat(pose_to[:, 3:])
  delta = np.asarray(pose_to[:, :3], np.float64) - np.asarray(pose_from[:, :3], np.float64)
  t = np.einsum("nji,nj->ni", r_from, delta)                       # R_from^T (p_to - p_from)
  rel = np.einsum("nji,njk->nik", r_from, r_to)                    # R_from^T R_to
  return np.concatenate([t, rotation_vectors(rel)], axis=1).astype(np.float32)


def episode_targets(action: np.ndarray, subgoal: np.ndarray, pose: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """One episode's (distance (T,) float32 steps, pose (T, 6) float32, valid (T,) bool), by the rule above."""
  action, subgoal = np.asarray(action), np.asarray(subgoal)
  t = len(action)
  reach = np.full(t, -1, np.int64)        # index of the step where s's subgoal is reached, -1: never
  nxt = -1
  for s in range(t - 1, -1, -1):          # backwards: the next SWITCH of the same subgoal run
    if s + 1 < t and subgoal[s + 1] != subgoal[s]:
      nxt = -1                            # a new run starts after s: its switches are not s's
    if action[s] == int(Action.SWITCH):
      nxt = s
    reach[s] = nxt
  valid = reach >= 0
  idx = np.where(valid, reach, np.arange(t))
  distance = np.where(valid, idx - np.arange(t), 0).astype(np.float32)
  rel = relative_poses(np.asarray(pose, np.float32), np.asarray(pose, np.float32)[idx])
  rel[~valid] = 0.0
  return distance, rel, valid


# Which target components a mirror negates: a horizontal (image-x) mirror is M = diag(-1, 1, 1) in the camera
# frame; a translation becomes M t, a rotation vector (an axial vector) det(M) M r = (r_x, -r_y, -r_z).
_HFLIP_SIGN = np.asarray([-1, 1, 1, 1, -1, -1], np.float32)
_VFLIP_SIGN = np.asarray([1, -1, 1, -1, 1, -1], np.float32)


def flip_pose(target: np.ndarray, horizontal: bool) -> np.ndarray:
  """The pose target of the mirrored frames (augment.flip_example)."""
  return (np.asarray(target, np.float32) * (_HFLIP_SIGN if horizontal else _VFLIP_SIGN)).astype(np.float32)


class StepSource(_EpisodeIndexed):
  """Policy examples: (P+1 history frames oldest first, subgoal) -> expert action, one per step of a split.

  At the start of an episode the history is padded by repeating its first frame, the way the runtime fills
  its frame buffer before it has P past frames; a history never reaches into the previous episode.

  `aux=True` adds aux_distance (), aux_pose (6,) and aux_valid () (the section below): derived once, at
  construction, from one pass over the split's records (~15 us each), and kept as arrays indexed by example.
  """

  def __init__(self, path: str, *, split: str = "all", history: int = 1, val_fraction: float = 0.1,
               split_salt: str = "", aux: bool = False):
    if history < 0:
      raise ValueError(f"history must be >= 0, got {history}")
    self.history = history
    super().__init__(path, split, val_fraction, split_salt)
    self._aux = self._aux_targets() if aux else None

  def _aux_targets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per example (anchor order): distance, pose, valid."""
    parts = []
    for row in self.episodes:
      start, length = int(row["start"]), int(row["length"])
      action, subgoal, pose = zip(*(self._reader.aux_fields(j) for j in range(start, start + length)))
      parts.append(episode_targets(np.asarray(action), np.asarray(subgoal), np.stack(pose)))
    if not parts:
      return np.zeros(0, np.float32), np.zeros((0, POSE_DIMS), np.float32), np.zeros(0, bool)
    # Anchors are every step of every episode, in table order (_anchor_range = (0, length)).
    return tuple(np.concatenate(p) for p in zip(*parts))

  def _anchor_range(self, length: int) -> tuple[int, int]:
    return 0, length

  def __getitem__(self, i: int) -> dict[str, Any]:
    index, episode = self._locate(int(i))
    start = int(episode["start"])
    rec = self._reader.record(index, episode)
    # Oldest first, clamped at the episode start (repeats its first frame); each record decoded once.
    decoded = {index: self._reader.image(rec, "observation/image", index)}
    for j in range(max(index - self.history, start), index):
      decoded[j] = self._reader.image(self._reader.record(j, episode), "observation/image", j)
    history = [decoded[max(index - back, start)] for back in range(self.history, -1, -1)]
    aux = {}
    if self._aux is not None:
      distance, pose, valid = self._aux
      aux = {"aux_distance": distance[i], "aux_pose": pose[i], "aux_valid": valid[i]}
    return {**aux,
        "obs": np.stack(history),
        "goal": self._reader.image(rec, "observation/goal", index),
        "action": np.int32(rec["action"]),
        "acceptable": np.asarray(rec["acceptable"], np.bool_),
        "episode_id": np.int32(rec["episode_id"]),
        "step_index": np.int32(rec["step_index"]),
        "generation": np.int32(rec["generation"]),
        "domain_id": self._domain_id(episode),
    }


class WindowSource(_EpisodeIndexed):
  """World-model windows: h+1 context frames, the K frames after them, and the K actions executed between.

  Step t's `executed_action` moves the scope from observation t to observation t+1, so the window anchored
  at step s (its last context frame) holds frames s-h..s, s+1..s+K and executed actions s..s+K-1. Only
  windows wholly inside one episode exist; an episode shorter than h+K+1 steps contributes none.
  """

  def __init__(self, path: str, *, split: str = "all", context: int = 1, horizon: int = 5,
               val_fraction: float = 0.1, split_salt: str = ""):
    if context < 0 or horizon < 1:
      raise ValueError(f"need context >= 0 and horizon >= 1, got {context}, {horizon}")
    self.context, self.horizon = context, horizon
    super().__init__(path, split, val_fraction, split_salt)

  def _anchor_range(self, length: int) -> tuple[int, int]:
    return self.context, max(length - self.context - self.horizon, 0)

  def __getitem__(self, i: int) -> dict[str, Any]:
    index, episode = self._locate(int(i))
    span = range(index - self.context, index + self.horizon + 1)
    recs = [self._reader.record(j, episode) for j in span]
    frames = [self._reader.image(r, "observation/image", j) for r, j in zip(recs, span)]
    h = self.context + 1
    return {
        "context": np.stack(frames[:h]),
        "future": np.stack(frames[h:]),
        "actions": np.asarray([r["executed_action"] for r in recs[h - 1:-1]], np.int32),
        "episode_id": np.int32(recs[h - 1]["episode_id"]),
        "step_index": np.int32(recs[h - 1]["step_index"]),
        "domain_id": self._domain_id(episode),
    }
