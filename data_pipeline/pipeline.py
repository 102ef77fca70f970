"""grain input pipelines for training and evaluation: mixture, shuffle, augment, batch, shard, resume.

Graph (training), per mixture component j:
  StepSource/WindowSource (train split) -> [host shard] -> shuffle(seed_j) -> repeat(num_epochs)
  -> augment (rng from seed, j, epoch, episode, step)
then mix(components, weights) -> batch(drop_remainder) -> read threads -> optional mp_prefetch workers.

Why this order: sharding first gives each host a disjoint slice of every component; shuffling the
component (every record, each epoch anew, since `repeat` reseeds upstream) before mixing is what grain needs
to keep the mixture proportions exact: `MapDataset.mix` interleaves its parents deterministically by weight,
so every batch carries the configured proportions up to rounding. With finite `num_epochs` the mixture ends
when its first component has been seen `num_epochs` times. All of it stays a `MapDataset` until the end, so
the iterator state is a position (plus, with workers, a per-worker layout) and resumes bit-exact:

  it = iter(make_pipeline(cfg))                  # a grain DatasetIterator
  state = it.get_state(); it.set_state(state)    # JSON-able dict
  # in an orbax CheckpointManager: ocp.args.Composite(..., dataset=grain.checkpoint.CheckpointSave(it)),
  # restored with grain.checkpoint.CheckpointRestore(it) into an iterator of the same config.

The state layout depends on `workers`: resume with the worker count that saved it. Batches themselves do
not: workers split the batch sequence round-robin and grain re-interleaves it in order.

Evaluation: the validation split of every component once, in order, no augmentation, weights ignored; each
host gets the same number of batches (shards padded to equal length, last batch padded) and a `valid` mask
marks the real rows, so a multi-host eval loop never waits on a host that ran out.
"""
from __future__ import annotations

import json
import math
from typing import Any, Sequence

import grain
import numpy as np

from broncho_jax.configs.inputs import policy_input_config as default_config  # noqa: F401  (re-exported)
from data_pipeline import augment
from data_pipeline.sources import StepSource, WindowSource


def mixture_entries(config) -> list[dict[str, Any]]:
  """The mixture as plain dicts with positive weights (accepts a JSON string, as a command-line flag gives)."""
  entries = json.loads(config.mixture) if isinstance(config.mixture, str) else list(config.mixture)
  out = []
  for j, e in enumerate(entries):
    e = dict(e)
    if not e.get("path"):
      raise ValueError(f"mixture entry {j} ({e.get('name', '?')}) has no dataset path")
    w = float(e.get("weight", 1.0))
    if w < 0 or not math.isfinite(w):
      raise ValueError(f"mixture entry {j} ({e.get('name', e['path'])}): weight must be >= 0, got {w}")
    if w > 0:
      out.append({"name": e.get("name", f"component{j}"), "path": e["path"], "weight": w})
  if not out:
    raise ValueError("the mixture has no component with a positive weight")
  return out


def host_shard(config) -> tuple[int, int]:
  """(shard index, shard count): this process of the JAX job unless the config pins them (tests, debugging)."""
  index, count = config.shard_index, config.shard_count
  if index is None or count is None:
    import jax  # only when not given: a pipeline must not initialise a backend just to be built in tests
    index = jax.process_index() if index is None else index
    count = jax.process_count() if count is None else count
  if not 0 <= index < count:
    raise ValueError(f"shard index {index} outside 0..{count - 1}")
  return int(index), int(count)


def make_source(config, path: str, split: str):
  """The random-access source of one mixture component for the configured example kind."""
  common = dict(split=split, val_fraction=config.val_fraction, split_salt=config.split_salt)
  if config.kind == "policy":
    return StepSource(path, history=config.history, aux=bool(config.get("aux_targets", False)), **common)
  if config.kind == "world_model":
    return WindowSource(path, context=config.context, horizon=config.horizon, **common)
  raise ValueError(f"unknown input kind {config.kind!r}; valid: 'policy', 'world_model'")


def _component_seed(seed: int, component: int) -> int:
  return int(np.random.SeedSequence([seed, component]).generate_state(1)[0])


class TrainExample(grain.transforms.MapWithIndex):
  """Tags, resizes and augments one example; module level so spawned workers can unpickle it."""

  def __init__(self, component: int, epoch_len: int, seed: int, params: augment.AugmentParams | None):
    self.component, self.epoch_len, self.seed, self.params = component, epoch_len, seed, params

  def map_with_index(self, index: int, example: dict[str, Any]) -> dict[str, Any]:
    ex = dict(example, source_id=np.int32(self.component), valid=np.True_)
    if self.params is None:
      return augment.fit_example(ex)
    # Position `index` in the repeated component is in epoch index // len; keyed by the example itself, the
    # draw is independent of shuffle order, host shard and worker count.
    epoch = index // self.epoch_len
    rng = np.random.default_rng([self.seed, self.component, epoch, int(ex["episode_id"]), int(ex["step_index"])])
    return augment.augment_example(ex, rng, self.params)


class PaddedShard:
  """Evaluation source: one host's strided share of the concatenated components, padded to equal length.

  Rows past the host's share repeat a real example with `valid=False` so all hosts run the same steps.
  """

  def __init__(self, sources: Sequence[Any], shard_index: int, shard_count: int):
    self.sources, self.shard_index, self.shard_count = list(sources), shard_index, shard_count
    self._offsets = np.cumsum([0] + [len(s) for s in self.sources])
    self.total = int(self._offsets[-1])
    if self.total == 0:
      raise ValueError("evaluation split is empty: no trajectory of any component fell on the validation side")

  def __len__(self) -> int:
    return -(-self.total // self.shard_count)

  def __getitem__(self, i: int) -> dict[str, Any]:
    g = self.shard_index + int(i) * self.shard_count
    valid = g < self.total
    g = g if valid else g % self.total
    j = int(np.searchsorted(self._offsets, g, side="right") - 1)
    ex = self.sources[j][g - int(self._offsets[j])]
    return augment.fit_example(dict(ex, source_id=np.int32(j), valid=np.bool_(valid)))


class PadBatch(grain.transforms.Map):
  """Pads a short final batch with zero rows (valid=False) to a fixed batch size: one compiled eval step."""

  def __init__(self, batch_size: int):
    self.batch_size = batch_size

  def map(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    n = len(batch["valid"])
    if n == self.batch_size:
      return batch
    return {k: np.concatenate([v, np.zeros((self.batch_size - n,) + v.shape[1:], v.dtype)])
            for k, v in batch.items()}


def _read_and_prefetch(ds: grain.MapDataset, config) -> grain.IterDataset:
  it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=config.read_threads,
                                               prefetch_buffer_size=config.read_buffer))
  if config.workers > 0:
    from absl import flags
    if not flags.FLAGS.is_parsed():
      # grain 0.2.18's worker start reads an absl flag directly and raises if flags were never parsed,
      # which is the case under any non-absl entry point (our argparse CLI, pytest, notebooks).
      flags.FLAGS.mark_as_parsed()
    it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=config.workers,
                                                           per_worker_buffer_size=config.worker_buffer))
  return it_ds


def make_pipeline(config, *, train: bool = True, split: str | None = None) -> grain.IterDataset:
  """Batches of examples as dicts of numpy arrays; `iter()` it for a checkpointable DatasetIterator.

  Policy batches: obs (B, P+1, 64, 85, 3) uint8, goal (B, 64, 85, 3) uint8, action (B,) int32,
  acceptable (B, 7) bool, episode_id/step_index/generation/domain_id/source_id (B,) int32, valid (B,) bool.
  World-model batches: context (B, h+1, ...), future (B, K, ...), actions (B, K) int32 + the same ints.
  `split` defaults to "train" for training and "val" for evaluation.
  """
  split = split or ("train" if train else "val")
  if config.seed < 0:
    raise ValueError(f"seed must be >= 0 (it seeds numpy generators), got {config.seed}")
  entries = mixture_entries(config)
  shard_index, shard_count = host_shard(config)
  sources = [make_source(config, e["path"], split) for e in entries]

  if not train:
    ds = grain.MapDataset.source(PaddedShard(sources, shard_index, shard_count))
    ds = ds.batch(config.batch_size, drop_remainder=False).map(PadBatch(config.batch_size))
    return _read_and_prefetch(ds, config)

  params = augment.AugmentParams.from_config(config.augment) if config.augment.enabled else None
  components = []
  for j, (e, src) in enumerate(zip(entries, sources)):
    ds = grain.MapDataset.source(src)[shard_index::shard_count]
    if len(ds) == 0:
      raise ValueError(f"mixture component {e['name']} ({e['path']}) has no {split} examples on shard "
                       f"{shard_index}/{shard_count} (history/horizon longer than its episodes?)")
    epoch_len = len(ds)
    if config.shuffle:
      ds = ds.shuffle(seed=_component_seed(config.seed, j))
    ds = ds.repeat(config.num_epochs)
    components.append(ds.map_with_index(TrainExample(j, epoch_len, config.seed, params)))
  ds = components[0] if len(components) == 1 else grain.MapDataset.mix(
      components, weights=[e["weight"] for e in entries])
  return _read_and_prefetch(ds.batch(config.batch_size, drop_remainder=True), config)
