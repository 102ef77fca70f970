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

from broncho_jax.actions import NUM_ACTIONS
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


class StepSource(_EpisodeIndexed):
  """Policy examples: (P+1 history frames oldest first, subgoal) -> expert action, one per step of a split.

  At the start of an episode the history is padded by repeating its first frame, the way the runtime fills
  its frame buffer before it has P past frames; a history never reaches into the previous episode.
  """

  def __init__(self, path: str, *, split: str = "all", history: int = 1, val_fraction: float = 0.1,
               split_salt: str = ""):
    if history < 0:
      raise ValueError(f"history must be >= 0, got {history}")
    self.history = history
    super().__init__(path, split, val_fraction, split_salt)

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
    return {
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
