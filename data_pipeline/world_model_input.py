"""World-model input: episode frames encoded once by the frozen VAE, then grain windows over the latents.

Why precompute rather than encode inside the DiT's train step: a window of h+1+K frames would be re-encoded
every time it is drawn (h+1+K encoder passes per example per step, more FLOPs than the small DiT step itself
on this CPU), and every frame would be PNG-decoded again. Each frame of a split is instead decoded and encoded
exactly once; a window is then index arithmetic over an in-memory latent table (a few MB at our scales), so
the trainer's input costs nothing. Augmentation survives: the horizontal mirror of every frame is encoded too,
and a window drawn mirrored takes the mirrored latents with LEFT and RIGHT swapped (as `augment.flip_example`
does for images). Photometric jitter is given up; the VAE saw it in its own training.

Windows follow `sources.WindowSource` (same episodes, trajectory-level split and anchors): h+1 context
frames s-h..s, K future frames s+1..s+K and the executed actions s..s+K-1.

The training dataset stays a grain `MapDataset` (shard -> shuffle -> repeat -> mirror draw -> batch), so its
iterator state is a position and resumes bit-exact as long as the latents are recomputed identically (same
frozen VAE, same data: encoding is deterministic).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import grain
import numpy as np

from data_pipeline import augment
from data_pipeline.pipeline import PadBatch, _component_seed, _read_and_prefetch
from data_pipeline.sources import WindowSource


@dataclasses.dataclass
class EpisodeFrames:
  """Every frame of one split of a step dataset, episode by episode, with the window anchors into them."""
  frames: np.ndarray           # (N, 64, 85, 3) uint8, episodes concatenated in table order
  executed: np.ndarray         # (N,) int32: the action executed at each step (moves frame i to i+1)
  episode_id: np.ndarray       # (N,) int32
  step_index: np.ndarray       # (N,) int32
  anchors: np.ndarray          # (W,) int64: row of each window's last context frame
  context: int                 # h (h+1 context frames)
  horizon: int                 # K


def load_frames(path: str, *, split: str, context: int, horizon: int, val_fraction: float = 0.1,
                split_salt: str = "") -> EpisodeFrames:
  """Decodes each frame of the split's episodes once (a window source would decode each h+K+1 times).

  Step datasets (demonstrations, benchmarks, recordings) and exploration-triplet datasets are both read;
  a triplet rollout of L moves is L+1 frames (each post frame is the next pre frame) and L actions.
  """
  if _is_triplet_dataset(path):
    return _load_triplet_frames(path, split=split, context=context, horizon=horizon, val_fraction=val_fraction,
                                split_salt=split_salt)
  windows = WindowSource(path, split=split, context=context, horizon=horizon, val_fraction=val_fraction,
                         split_salt=split_salt)
  reader = windows._reader  # same package: the step reader parses single fields without decoding images
  frames, executed, episode_id, step_index, offset = [], [], [], [], {}
  row = 0
  for ep in windows.episodes:
    start, length = int(ep["start"]), int(ep["length"])
    offset[start] = row
    for j in range(start, start + length):
      rec = reader.record(j, ep)
      frames.append(reader.image(rec, "observation/image", j))
      executed.append(rec["executed_action"])
      episode_id.append(rec["episode_id"])
      step_index.append(rec["step_index"])
    row += length
  if not frames:
    raise ValueError(f"{path}: split {split!r} holds no episodes")
  starts = np.asarray(sorted(offset))
  records = np.asarray([windows.record_index(i) for i in range(len(windows))], np.int64)
  ep_start = starts[np.searchsorted(starts, records, side="right") - 1] if len(records) else records
  anchors = np.asarray([offset[int(s)] for s in ep_start], np.int64) + (records - ep_start)
  return EpisodeFrames(frames=augment.fit_model_size(np.stack(frames)), executed=np.asarray(executed, np.int32),
                       episode_id=np.asarray(episode_id, np.int32), step_index=np.asarray(step_index, np.int32),
                       anchors=anchors, context=context, horizon=horizon)


def _is_triplet_dataset(path: str) -> bool:
  import os
  features = os.path.join(path, "features.json")
  if not os.path.exists(features):
    return False
  with open(features) as f:
    return '"pre"' in f.read()   # the triplet schema's nested pre/post groups (schema.tfds_triplet_features)


def _load_triplet_frames(path: str, *, split: str, context: int, horizon: int, val_fraction: float,
                         split_salt: str) -> EpisodeFrames:
  """Exploration rollouts as frame sequences: random actions, so every action's effect is in the data."""
  from data_pipeline import tfds_io
  from data_pipeline.sources import split_episodes
  source, table = tfds_io.open_step_dataset(path)
  frames, executed, episode_id, step_index, anchors = [], [], [], [], []
  row = 0
  for ep in split_episodes(table, split, val_fraction, split_salt):
    start, length = int(ep["start"]), int(ep["length"])
    recs = [source[j] for j in range(start, start + length)]
    frames += [r["pre"]["image"] for r in recs] + [recs[-1]["post"]["image"]]
    executed += [int(r["action"]) for r in recs] + [0]       # the last frame has no move after it
    episode_id += [int(ep["episode_id"])] * (length + 1)
    step_index += list(range(length + 1))
    count = max(length + 1 - context - horizon, 0)
    anchors += list(range(row + context, row + context + count))
    row += length + 1
  if not frames:
    raise ValueError(f"{path}: split {split!r} holds no episodes")
  return EpisodeFrames(frames=augment.fit_model_size(np.stack(frames).astype(np.uint8)),
                       executed=np.asarray(executed, np.int32), episode_id=np.asarray(episode_id, np.int32),
                       step_index=np.asarray(step_index, np.int32), anchors=np.asarray(anchors, np.int64),
                       context=context, horizon=horizon)


def encode_all(encode_fn: Callable[[np.ndarray], np.ndarray], frames: np.ndarray, batch: int = 64) -> np.ndarray:
  """Latents of every frame, in fixed-size batches (the last one padded) so `encode_fn` compiles once."""
  out = []
  for i in range(0, len(frames), batch):
    chunk = frames[i:i + batch]
    pad = batch - len(chunk)
    if pad:
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
    out.append(np.asarray(encode_fn(chunk))[:batch - pad])
  return np.concatenate(out).astype(np.float32)


@dataclasses.dataclass
class LatentWindows:
  """Random-access windows over precomputed latents (a grain data source); mirrored latents optional."""
  latents: np.ndarray                 # (N, h, w, c)
  latents_mirrored: np.ndarray | None
  frames: EpisodeFrames

  def __len__(self) -> int:
    return len(self.frames.anchors)

  def __getitem__(self, i: int) -> dict:
    f = self.frames
    a = int(f.anchors[int(i)])
    span = slice(a - f.context, a + f.horizon + 1)
    ex = {"latents": self.latents[span], "actions": f.executed[a:a + f.horizon],
          "episode_id": f.episode_id[a], "step_index": f.step_index[a]}
    if self.latents_mirrored is not None:
      ex["latents_mirrored"] = self.latents_mirrored[span]
    return ex


class MirrorDraw(grain.transforms.MapWithIndex):
  """Takes the mirrored window (LEFT<->RIGHT swapped) with probability p, keyed by (seed, epoch, example)."""

  def __init__(self, p: float, seed: int, epoch_len: int):
    self.p, self.seed, self.epoch_len = float(p), int(seed), int(epoch_len)

  def map_with_index(self, index: int, ex: dict) -> dict:
    ex = dict(ex)
    mirrored = ex.pop("latents_mirrored", None)
    rng = np.random.default_rng([self.seed, index // self.epoch_len, int(ex["episode_id"]), int(ex["step_index"])])
    if mirrored is not None and rng.random() < self.p:
      ex["latents"] = mirrored
      ex["actions"] = augment.swap_labels({"actions": ex["actions"]}, augment._HFLIP)["actions"]
    return ex


class _Valid(grain.transforms.Map):
  def map(self, ex: dict) -> dict:
    return dict(ex, valid=np.True_)


def train_dataset(sources: list[LatentWindows], weights: list[float], *, batch_size: int, seed: int,
                  mirror_p: float, shard_index: int = 0, shard_count: int = 1, read_threads: int = 1):
  """Endless shuffled batches {latents (B, F, h, w, c), actions (B, K), episode_id, step_index, valid}."""
  components = []
  for j, src in enumerate(sources):
    ds = grain.MapDataset.source(src)[shard_index::shard_count]
    if len(ds) == 0:
      raise ValueError(f"world-model component {j} has no training windows on shard {shard_index}/{shard_count}")
    epoch_len = len(ds)
    ds = ds.shuffle(seed=_component_seed(seed, j)).repeat(None)
    components.append(ds.map_with_index(MirrorDraw(mirror_p, _component_seed(seed, j), epoch_len)).map(_Valid()))
  ds = components[0] if len(components) == 1 else grain.MapDataset.mix(components, weights=weights)
  cfg = _ReadConfig(read_threads)
  return _read_and_prefetch(ds.batch(batch_size, drop_remainder=True), cfg)


class _EvalRows:
  """One host's strided share of the concatenated sources, padded (valid=False) to equal length."""

  def __init__(self, sources: list[LatentWindows], shard_index: int, shard_count: int):
    self.sources, self.shard_index, self.shard_count = sources, shard_index, shard_count
    self._offsets = np.cumsum([0] + [len(s) for s in sources])
    self.total = int(self._offsets[-1])
    if self.total == 0:
      raise ValueError("world-model evaluation split has no windows (episodes shorter than context + horizon?)")

  def __len__(self) -> int:
    return -(-self.total // self.shard_count)

  def __getitem__(self, i: int) -> dict:
    g = self.shard_index + int(i) * self.shard_count
    valid = g < self.total
    g = g if valid else g % self.total
    j = int(np.searchsorted(self._offsets, g, side="right") - 1)
    ex = dict(self.sources[j][g - int(self._offsets[j])])
    ex.pop("latents_mirrored", None)
    return dict(ex, valid=np.bool_(valid))


def eval_dataset(sources: list[LatentWindows], *, batch_size: int, shard_index: int = 0, shard_count: int = 1,
                 shuffle_seed: int | None = None):
  """Every window once (in order, or in one seeded shuffle), no mirroring; the last batch padded to
  `batch_size` (see `valid`)."""
  ds = grain.MapDataset.source(_EvalRows(sources, shard_index, shard_count))
  if shuffle_seed is not None:
    ds = ds.shuffle(seed=shuffle_seed)
  return ds.batch(batch_size, drop_remainder=False).map(PadBatch(batch_size))


@dataclasses.dataclass
class _ReadConfig:
  read_threads: int
  read_buffer: int = 4
  workers: int = 0
