"""Synthetic phantom instances: exploration triplets whose post-action frame CycleGAN moved into the virtual domain.

The paper's style-transfer-augmented generation: each exploration triplet (pre-action real frame, post-action
real frame, executed action) becomes one policy instance (observation = pre frame, goal = G_rv(post frame),
label = the executed action), because the executed action is what leads from the observation to the view of
the goal. Written as a step dataset of the shared schema (domain `phantom_synthetic`, source `cyclegan`), so
the grain pipeline mixes it in like any other component:

  broncho synthesize --cyclegan runs/cyclegan_small \
      --explore data/broncho_exploration/phantom-scale0p5-seed0/1.0.0 --data-dir data
  # then: --config.input.mixture='[..., {"name": "phantom_synthetic", "path": "<printed path>", "weight": 1}]'

Grouping: the kept triplets of one exploration rollout stay in rollout order as one episode, so a record's
observation history is the frames the scope really saw before it (post of step t = pre of step t+1). A
triplet whose move the wall blocked completely (post frame = pre frame, acceptable set {switch} without the
executed action) teaches nothing about its action and breaks the schema's label-in-set rule: it is dropped,
and the rollout is cut there into separate episodes that share its trajectory id (one side of every split).
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
from typing import Any, Callable, Iterator

import numpy as np
from tqdm import tqdm

from broncho_jax.configs.datasets import BUILDER_NAMES
from data_pipeline import schema, tfds_io

SOURCE = "cyclegan"
DOMAIN = "phantom_synthetic"


class SyntheticInstances(tfds_io.StepDatasetBuilder, skip_registration=True):
  """Synthetic phantom instances from exploration triplets and a CycleGAN (real -> virtual) generator.

  Each step: the pre-action real frame as observation, the translated post-action frame as the virtual goal,
  the executed exploratory action as the label (also `executed_action`), the simulator's acceptable set
  toward the post-action pose, the pre-action pose, generation and contact. Domain `phantom_synthetic`.
  Config names are `<exploration config>-<generator tag>`.
  """
  name = BUILDER_NAMES["synthetic"]


def read_triplets(explore_path: str) -> tuple[list[dict], dict[str, np.ndarray]]:
  """(episode table, flat triplet fields in record order) of a built exploration dataset."""
  source, table = tfds_io.open_step_dataset(explore_path)
  if not len(source):
    raise ValueError(f"{explore_path}: empty exploration dataset")
  first = source[0]
  if "pre" not in first or "post" not in first:
    raise ValueError(f"{explore_path}: not an exploration-triplet dataset (records have {sorted(first)})")
  recs = [source[i] for i in range(len(source))]
  fields = {
      "pre/image": np.stack([r["pre"]["image"] for r in recs]),
      "post/image": np.stack([r["post"]["image"] for r in recs]),
      "pre/pose": np.stack([r["pre"]["pose"] for r in recs]).astype(np.float32),
      **{k: np.asarray([r[k] for r in recs]) for k in ("action", "acceptable", "contact", "generation",
                                                        "episode_id", "step_index")},
  }
  return table, fields


def translate_all(translate: Callable[[np.ndarray], np.ndarray], images: np.ndarray, batch_size: int = 32,
                  progress: bool = True, desc: str = "translate") -> np.ndarray:
  """uint8 frames through a batched translator in fixed-size batches (the last one padded: one compile)."""
  out = []
  for start in tqdm(range(0, len(images), batch_size), desc=desc, disable=not progress):
    chunk = images[start:start + batch_size]
    pad = batch_size - len(chunk)
    if pad:
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
    out.append(np.asarray(translate(chunk))[:batch_size - pad])
  return np.concatenate(out)


def synthetic_episodes(table: list[dict], fields: dict[str, np.ndarray], goals: np.ndarray,
                       stats: dict | None = None) -> Iterator[dict[str, Any]]:
  """Step-schema episodes from triplets and their translated post frames `goals` (one per record)."""
  stats = {} if stats is None else stats
  stats.update(kept=0, dropped_blocked=0, runs=0)
  for row in table:
    start, length = int(row["start"]), int(row["length"])
    idx = np.arange(start, start + length)
    if not (fields["episode_id"][idx] == int(row["episode_id"])).all() or \
       not (fields["step_index"][idx] == np.arange(length)).all():
      raise ValueError(f"exploration episode {row['episode_id']}: records are not in episode order")
    acts = fields["action"][idx].astype(np.int64)
    keep = fields["acceptable"][idx][np.arange(length), acts].astype(bool)
    stats["dropped_blocked"] += int((~keep).sum())
    # Runs of consecutive kept steps: each is one episode with a true observation history.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], keep.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
      sel = idx[a:b]
      t = len(sel)
      first, last = np.zeros(t, bool), np.zeros(t, bool)
      first[0], last[-1] = True, True
      stats["kept"] += t
      stats["runs"] += 1
      yield {
          "observation/image": fields["pre/image"][sel], "observation/goal": goals[sel],
          "observation/pose": fields["pre/pose"][sel],
          "action": fields["action"][sel].astype(np.int64),
          "executed_action": fields["action"][sel].astype(np.int64),
          "acceptable": fields["acceptable"][sel].astype(bool), "is_first": first, "is_last": last,
          "generation": fields["generation"][sel].astype(np.int64),
          "subgoal_index": np.arange(a, b, dtype=np.int64),  # the step in its rollout (each goal is its own)
          "contact": fields["contact"][sel].astype(bool),
          "domain": DOMAIN, "tree_id": _text(row["tree_id"]), "target": _text(row["target"]),
          "trajectory_id": f"synthetic/{_text(row['trajectory_id'])}", "source": SOURCE,
      }


def _text(v) -> str:
  return v.decode() if isinstance(v, bytes) else str(v)


def synthesize(explore_path: str, translate: Callable[[np.ndarray], np.ndarray], data_dir: str, tag: str, *,
               batch_size: int = 32, progress: bool = True, extra_metadata: dict | None = None) -> dict[str, Any]:
  """Translates every post frame of `explore_path` with `translate` (uint8 batch -> uint8 batch, jitted) and
  writes the synthetic dataset under `data_dir`; returns {path, instances, episodes, dropped_blocked, ...}.
  An existing complete dataset of the same name is reused."""
  explore_config = os.path.basename(os.path.dirname(os.path.normpath(explore_path)))
  config_name = f"{explore_config}-{tag}"
  path = os.path.join(data_dir, SyntheticInstances.name, config_name, str(SyntheticInstances.VERSION))
  if os.path.exists(os.path.join(path, "dataset_info.json")):
    with open(os.path.join(path, "metadata.json")) as f:
      meta = json.load(f)
    return {"path": path, "instances": int(sum(r["length"] for r in meta["episodes"])),
            "episodes": len(meta["episodes"]), "dropped_blocked": meta.get("dropped_blocked"), "reused": True}
  table, fields = read_triplets(explore_path)
  goals = translate_all(translate, fields["post/image"], batch_size, progress, desc="synthesis: translate")
  if goals.shape != fields["post/image"].shape or goals.dtype != np.uint8:
    raise ValueError(f"translate returned {goals.shape} {goals.dtype}, expected {fields['post/image'].shape} uint8")
  stats: dict = {}
  episodes = list(synthetic_episodes(table, fields, goals, stats))  # in memory: the counts go in the metadata
  for k, ep in enumerate(episodes):
    schema.validate_episode(ep, where=f"synthetic episode {k}")
  # (Not under the key "episodes": that is the episode table the builder writes.)
  extra = {"dataset": "phantom_synthetic", "domain": DOMAIN, "explore_path": os.path.abspath(explore_path),
           "tag": tag, "kept_instances": stats["kept"], "dropped_blocked": stats["dropped_blocked"],
           **(extra_metadata or {})}
  config = tfds_io.StepBuilderConfig(name=config_name, description=SyntheticInstances.__doc__,
                                     episodes_fn=lambda: iter(episodes), extra_metadata=extra)
  if not progress:
    import tensorflow_datasets as tfds
    tfds.disable_progress_bar()
  with contextlib.redirect_stdout(sys.stderr):  # TFDS prints to stdout; our stdout is one JSON line
    builder = tfds_io.build_step_dataset(SyntheticInstances, config, data_dir)
  return {"path": builder.data_dir, "instances": stats["kept"], "episodes": stats["runs"],
          "dropped_blocked": stats["dropped_blocked"], "reused": False}
