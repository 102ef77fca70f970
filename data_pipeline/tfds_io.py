"""Writing and reading flat step datasets with TFDS (array_record), without TensorFlow.

`StepDatasetBuilder` is a `GeneratorBasedBuilder` fed by any iterator of numpy episodes in the schema of
`schema.py`. Images go in as PNG bytes encoded with OpenCV, which is what lets TFDS build array_record
files with no TensorFlow installed. Shuffling is disabled so records keep episode order (record i-1 is the
step before record i); the episode table goes into the dataset metadata. TFDS writes into an `.incomplete`
directory and renames it at the end, so a killed build never leaves a dataset that reads as complete.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Callable, Iterable, Iterator

import cv2
import numpy as np
import tensorflow_datasets as tfds

from data_pipeline import schema

# Optional per-episode strings copied into the episode table (not into the records) when an episode has them:
# `parent_trajectory`, the flight a relabelled copy was made from, which the train/val split follows.
OPTIONAL_EPISODE_META = ("parent_trajectory",)


def encode_png(image_rgb: np.ndarray) -> bytes:
  ok, buf = cv2.imencode(".png", np.ascontiguousarray(image_rgb[..., ::-1]))  # OpenCV wants BGR
  if not ok:
    raise ValueError("PNG encoding failed")
  return buf.tobytes()


def episode_records(ep: dict[str, Any], episode_id: int) -> Iterator[dict[str, Any]]:
  """The flat step records of one numpy episode (images as PNG bytes)."""
  t = schema.validate_episode(ep, where=f"episode {episode_id}")
  for i in range(t):
    yield {
        "observation": {"image": encode_png(ep["observation/image"][i]),
                        "goal": encode_png(ep["observation/goal"][i]),
                        "pose": np.asarray(ep["observation/pose"][i], np.float32)},
        "action": int(ep["action"][i]), "executed_action": int(ep["executed_action"][i]),
        "acceptable": np.asarray(ep["acceptable"][i], np.bool_),
        "is_first": bool(ep["is_first"][i]), "is_last": bool(ep["is_last"][i]),
        "generation": int(ep["generation"][i]), "subgoal_index": int(ep["subgoal_index"][i]),
        "contact": bool(ep["contact"][i]), "episode_id": int(episode_id), "step_index": i,
        **{k: ep[k] for k in schema.EPISODE_META_FIELDS},
    }


@dataclasses.dataclass
class StepBuilderConfig(tfds.core.BuilderConfig):
  """`episodes_fn()` returns the iterator of numpy episodes to write; `extra_metadata` lands in the metadata."""
  episodes_fn: Callable[[], Iterable[dict[str, Any]]] | None = None
  extra_metadata: dict | None = None


class StepDatasetBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
  """A flat step dataset; subclass with a `name` (and `VERSION`) per dataset family."""

  # TFDS looks for a download-checksums file beside the builder's module via importlib resources, which fails
  # for builders outside the TFDS tree under some setuptools/namespace-package set-ups. These builders download
  # nothing, so there is no checksums file to find: no code path, as for a builder defined in a script.
  code_path = None
  VERSION = tfds.core.Version(schema.SCHEMA_VERSION)
  RELEASE_NOTES = {schema.SCHEMA_VERSION: "Step schema 1: flat RLDS fields, episode order, episode table."}

  def _features(self):
    """The record features; a family with another record type (exploration triplets) overrides this."""
    return schema.tfds_features()

  def _records(self, ep: dict[str, Any], episode_id: int) -> Iterator[dict[str, Any]]:
    return episode_records(ep, episode_id)

  def _info(self) -> tfds.core.DatasetInfo:
    return tfds.core.DatasetInfo(
        builder=self, description=self.__doc__, features=self._features(), disable_shuffling=True,
        metadata=tfds.core.MetadataDict())

  def _split_generators(self, dl_manager):
    del dl_manager
    return {"train": self._generate_examples()}

  def _generate_examples(self):
    cfg = self.builder_config
    if cfg is None or cfg.episodes_fn is None:
      raise ValueError(f"{self.name}: this builder needs a StepBuilderConfig with episodes_fn to generate data")
    table, record = [], 0
    for episode_id, ep in enumerate(cfg.episodes_fn()):
      n = 0
      for rec in self._records(ep, episode_id):
        # Keys are the record index: with shuffling disabled, TFDS writes them in this order.
        yield record + n, rec
        n += 1
      table.append({"episode_id": episode_id, "start": record, "length": n,
                    **{k: ep[k] for k in schema.EPISODE_META_FIELDS},
                    **{k: str(ep[k]) for k in OPTIONAL_EPISODE_META if k in ep}})
      record += n
    self.info.metadata["episodes"] = table
    self.info.metadata["schema_version"] = schema.SCHEMA_VERSION
    self.info.metadata.update(cfg.extra_metadata or {})


def build_step_dataset(builder_cls, config: StepBuilderConfig, data_dir: str) -> tfds.core.DatasetBuilder:
  """Builds (or reuses, if complete) one dataset; returns the builder."""
  builder = builder_cls(config=config, data_dir=data_dir)
  builder.download_and_prepare(file_format="array_record",
                               download_config=tfds.download.DownloadConfig(verify_ssl=False))
  return builder


def open_step_dataset(path: str):
  """(data source of step records, episode table) for a built dataset directory (the one with dataset_info.json)."""
  info_path = os.path.join(path, "dataset_info.json")
  if not os.path.exists(info_path):
    raise FileNotFoundError(f"{path}: not a built dataset (no dataset_info.json; an interrupted build leaves "
                            f"only an .incomplete directory)")
  builder = tfds.builder_from_directory(path)
  source = builder.as_data_source(split="train")
  table = _episode_table(builder, path)
  return source, table


def _episode_table(builder, path: str) -> list[dict]:
  table = builder.info.metadata.get("episodes") if builder.info.metadata is not None else None
  if table is None:  # metadata.json sits beside dataset_info.json
    meta_file = os.path.join(path, "metadata.json")
    if not os.path.exists(meta_file):
      raise ValueError(f"{path}: dataset has no episode table in its metadata")
    with open(meta_file) as f:
      table = json.load(f)["episodes"]
  return list(table)
