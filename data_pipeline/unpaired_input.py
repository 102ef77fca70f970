"""Unpaired real-style / virtual-style frames for CycleGAN training (grain), and virtual views at stored poses.

CycleGAN needs two piles of frames with no correspondence between them. Real frames: the exploration
triplets' pre-action images (what the synthesis later translates comes from the same distribution) and/or
demonstration observations. Virtual frames: the demonstrations' subgoal views (the goals the policy sees at
run time, each view stored once) and virtual views rendered at the demonstrations' own scope poses, which
cover the off-centre, tilted, near-wall poses of real frames far better than centreline subgoal views do.
No virtual frame is rendered at the pose of a real training frame: the two piles stay unpaired.

A component is `{"path": <built dataset dir>, "field": <record field>, "unique": bool, "render": ""}`:
`field` an image field (`pre/image`, `post/image`, `observation/image`, `observation/goal`) or, with
`render: "virtual"`, a pose field (`observation/pose`, `pre/pose`, `post/pose`) at which virtual views are
rendered once when the pipeline is built. Frames come from one side of the trajectory split (`split`), so
a CycleGAN trained on the train side can be judged on held-out trajectories.

The pipeline: real frames (shuffled, repeated) -> each paired with a virtual frame drawn by a seeded
generator keyed on the example's position (the reference's "unaligned" dataset: index i for A, a random
index for B) -> optional horizontal flip of each frame -> batch. All of it is a grain MapDataset, so the
iterator state is a position and resumes exactly. In a multi-process job each process takes a strided shard
of both piles (its real frames, and the virtual frames it draws from): the processes read disjoint frames and
together cover every one.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import re
from typing import Any, Sequence

import grain
import numpy as np

from broncho_jax.configs.inputs import unpaired_input_config as default_config  # noqa: F401  (re-exported)
from data_pipeline import augment, schema, sources, tfds_io

_POSE_FIELDS = ("observation/pose", "pre/pose", "post/pose")


# ------------------------------------------------------------------------------------------ reading frames
def _entries(spec) -> list[dict[str, Any]]:
  entries = json.loads(spec) if isinstance(spec, str) else [dict(e) for e in spec]
  out = []
  for j, e in enumerate(entries):
    if not e.get("path"):
      raise ValueError(f"unpaired input component {j} has no dataset path")
    if not e.get("field"):
      raise ValueError(f"unpaired input component {j} ({e['path']}) names no field")
    render = e.get("render", "") or ""
    if render not in ("", "virtual"):
      raise ValueError(f"component {j}: render must be '' or 'virtual', got {render!r}")
    if bool(render) != (e["field"] in _POSE_FIELDS):
      raise ValueError(f"component {j}: field {e['field']!r} " + ("is a pose: set render" if not render
                                                                  else f"is not a pose field {_POSE_FIELDS}"))
    out.append({"path": e["path"], "field": e["field"], "unique": bool(e.get("unique", False)), "render": render})
  return out


def read_field(path: str, field: str, split: str = "all", val_fraction: float = 0.1, split_salt: str = "",
               unique: bool = False) -> tuple[np.ndarray, list[dict]]:
  """(values, per-value episode rows) of one field of a built dataset (step or triplet schema), one split.

  Image fields come back as uint8 (N, H, W, 3) (decoded PNGs), pose fields as float32 (N, 7). `unique`
  keeps each distinct image once (the demonstrations repeat a subgoal's view on every step toward it).
  """
  import tensorflow_datasets as tfds
  from tensorflow_datasets.proto import tf_example_pb2
  source, table = tfds_io.open_step_dataset(path)
  raw = dataclasses.replace(source, deserialize_method=tfds.decode.DeserializeMethod.RAW_BYTES)
  rows = sources.split_episodes(table, split, val_fraction, split_salt)
  values, owners, seen = [], [], set()
  for row in rows:
    for index in range(int(row["start"]), int(row["start"]) + int(row["length"])):
      feats = tf_example_pb2.Example.FromString(raw[index]).features.feature
      if field not in feats:
        raise ValueError(f"{path}: record {index} has no field {field!r} (has {sorted(feats)})")
      if field in _POSE_FIELDS:
        values.append(np.asarray(feats[field].float_list.value, np.float32))
      else:
        data = feats[field].bytes_list.value[0]
        if unique:
          if data in seen:
            continue
          seen.add(data)
        values.append(sources.decode_png(data))
      owners.append(row)
  if not values:
    raise ValueError(f"{path}: no records of field {field!r} on the {split!r} side of the split")
  return np.stack(values), owners


@functools.lru_cache(maxsize=4)
def world_for_tree(tree_id: str):
  """A render-only simulator world (`generate.World`, no plans) of a stored tree id: `phantom-s0`,
  `phantom-heldout-s1000` or `porcine-s110`. Planning every target (`generate.world`) costs minutes on this
  CPU and rendering needs only the scene."""
  from broncho_jax.sim import airway_gen
  from broncho_jax.sim.scene import scene_from_tree
  from data_pipeline import generate
  m = re.fullmatch(r"(phantom|phantom-heldout|porcine)-s(\d+)", tree_id)
  if m is None:
    raise ValueError(f"cannot rebuild the tree of id {tree_id!r} (expected phantom-s<N>, phantom-heldout-s<N> "
                     f"or porcine-s<N>)")
  kind, seed = m.group(1), int(m.group(2))
  tree = {"phantom": airway_gen.default_phantom, "phantom-heldout": airway_gen.heldout_phantom,
          "porcine": airway_gen.make_porcine_tree}[kind](seed)
  if tree.tree_id != tree_id:
    raise ValueError(f"tree id {tree_id!r} rebuilt as {tree.tree_id!r}: generator mismatch")
  scene = scene_from_tree(tree, bucket=generate.SCENE_ROWS)
  return generate.World(tree, scene, {}, np.asarray(tree.root.end, np.float32))


def render_at_poses(tree_id: str, poses_Nx7: np.ndarray, style: str = "virtual", seed: int = 0) -> np.ndarray:
  """uint8 frames (N, 64, 85, 3) of one tree at stored poses (position mm + quaternion w, x, y, z).

  Virtual views use the CT-like clean look (noise-free); real views the phantom appearance of that tree.
  """
  import jax
  from broncho_jax.sim import appearance, pose as pose_lib
  from data_pipeline import generate
  w = world_for_tree(tree_id)
  poses = np.asarray(poses_Nx7, np.float32)
  rotations = pose_lib.matrix_from_quat(poses[:, 3:]).astype(np.float32)
  params = appearance.virtual_appearance() if style == "virtual" else appearance.appearance_for_domain(
      "phantom", w.tree.seed)
  keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(seed), len(poses))))
  return generate.render_uint8(w, poses[:, :3], rotations, params, keys, style=style, chunk=64)


def load_frames(spec: Sequence[dict], split: str, val_fraction: float, split_salt: str = "") -> np.ndarray:
  """Every frame of a list of components, uint8 (N, 64, 85, 3)."""
  out = []
  for e in _entries(spec):
    values, owners = read_field(e["path"], e["field"], split, val_fraction, split_salt, e["unique"])
    if e["render"]:
      trees = np.asarray([str(r["tree_id"]) for r in owners])
      frames = np.empty((len(values),) + schema.IMAGE_SHAPE, np.uint8)
      for tree in np.unique(trees):
        sel = np.flatnonzero(trees == tree)
        frames[sel] = render_at_poses(str(tree), values[sel], e["render"])
      values = frames
    out.append(augment.fit_model_size(values))
  return np.concatenate(out)


# ------------------------------------------------------------------------------------------ the pipeline
class ArraySource:
  """A grain random-access source over an in-memory frame array."""

  def __init__(self, frames: np.ndarray):
    self.frames = frames

  def __len__(self) -> int:
    return len(self.frames)

  def __getitem__(self, i: int) -> np.ndarray:
    return self.frames[int(i)]


class PairWithVirtual(grain.transforms.MapWithIndex):
  """Attaches a virtual frame drawn from (seed, position) to each real frame, and flips each independently."""

  def __init__(self, virtual: np.ndarray, seed: int, flip: bool):
    self.virtual, self.seed, self.flip = virtual, seed, flip

  def map_with_index(self, index: int, real: np.ndarray) -> dict[str, np.ndarray]:
    rng = np.random.default_rng([self.seed, int(index)])
    virtual = self.virtual[rng.integers(len(self.virtual))]
    if self.flip:
      real = real[:, ::-1] if rng.random() < 0.5 else real
      virtual = virtual[:, ::-1] if rng.random() < 0.5 else virtual
    return {"real": np.ascontiguousarray(real), "virtual": np.ascontiguousarray(virtual)}


def make_pipeline(config, real: np.ndarray | None = None, virtual: np.ndarray | None = None,
                  shard_index: int = 0, shard_count: int = 1) -> grain.IterDataset:
  """Endless batches {"real": (B, 64, 85, 3) uint8, "virtual": (B, 64, 85, 3) uint8}; `iter()` it.

  `real` / `virtual` override the configured components (tests, notebooks).
  """
  if config.seed < 0:
    raise ValueError(f"seed must be >= 0, got {config.seed}")
  if real is None:
    real = load_frames(config.real, config.split, config.val_fraction, config.split_salt)
  if virtual is None:
    virtual = load_frames(config.virtual, config.split, config.val_fraction, config.split_salt)
  ds = grain.MapDataset.source(ArraySource(real))[shard_index::shard_count]
  virtual = virtual[shard_index::shard_count]   # this process draws its virtual frames from its own shard too
  if len(ds) == 0 or len(virtual) == 0:
    raise ValueError(f"no real or no virtual frames on shard {shard_index}/{shard_count} "
                     f"({len(ds)} real, {len(virtual)} virtual)")
  ds = ds.shuffle(seed=int(config.seed)).repeat()
  ds = ds.map_with_index(PairWithVirtual(virtual, int(config.seed) * 7919 + shard_index, bool(config.flip)))
  ds = ds.batch(int(config.batch_size), drop_remainder=True)
  return ds.to_iter_dataset(grain.ReadOptions(num_threads=int(config.read_threads),
                                              prefetch_buffer_size=int(config.read_buffer)))


def paired_frames(explore_path: str, n: int, *, split: str = "val", val_fraction: float = 0.1,
                  split_salt: str = "", seed: int = 0) -> dict[str, np.ndarray]:
  """Up to `n` triplets of one split of an exploration dataset (a seeded sample, in record order):
  {"pre", "post": real uint8 frames, "true_virtual": virtual views rendered at the post poses}."""
  if n < 1:
    raise ValueError(f"n must be >= 1, got {n}")
  post, owners = read_field(explore_path, "post/image", split, val_fraction, split_salt)
  pre, _ = read_field(explore_path, "pre/image", split, val_fraction, split_salt)
  poses, _ = read_field(explore_path, "post/pose", split, val_fraction, split_salt)
  pick = np.sort(np.random.default_rng(seed).permutation(len(post))[:n])
  trees = np.asarray([str(owners[i]["tree_id"]) for i in pick])
  virtual = np.empty((len(pick),) + post.shape[1:], np.uint8)
  for tree in np.unique(trees):
    sel = np.flatnonzero(trees == tree)
    virtual[sel] = render_at_poses(str(tree), poses[pick[sel]], "virtual")
  return {"pre": pre[pick], "post": post[pick], "true_virtual": virtual}
