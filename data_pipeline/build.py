"""`broncho data build`: generate a dataset in resumable shards, then write it with TFDS.

Phase 1, generation (the expensive part: flying and rendering): the dataset's shards (`corpus.shard_plan`)
are generated in order and each is cached as one `.npz` under `<data_dir>/_shards/<builder>/<config>/`,
written to a temporary file and moved into place with `os.replace`, so a shard file exists only whole.
A killed build resumes at the first missing shard; shards already there are not regenerated. `plan.json`
beside them fixes what they are (dataset, scale, seed, budgets, generator version and config hash): shards
of another plan are never mixed in. Shards load with `allow_pickle=False`.
Phase 2, writing: TFDS writes array_record from the shards into an `incomplete.*` directory and renames it
when done, so a killed write leaves nothing that reads as a dataset; the rerun writes again from the
shards. A complete dataset is reused only when its metadata records this generator version and the hash of the
generator config it would be built with now (`config_hash`); otherwise the build stops with an error naming
`--rebuild` (`rebuild=True`), which deletes the dataset and its shards and generates it anew. Shards are
deleted after a successful write unless `keep_shards`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import re
import shutil
import sys
import time
import zipfile
from typing import Any, Iterator

import numpy as np
from tqdm import tqdm

from broncho_jax.formats import recorded
from data_pipeline import builders, corpus, generate, schema, tfds_io

GENERATOR_VERSION = "4"   # bump when generation changes what a shard of the same plan contains (2: keyframe subgoals,
                          # 3: keyframes right after a turn, 4: labels that keep the tip off the wall)
_DEDUP_FIELDS = ("observation/goal",)  # consecutive steps share their subgoal's view: store each view once


def config_hash(cfg: generate.GenConfig) -> str:
  """A short hash of the generator settings (the dataset's `corpus.gen_config`): part of a built dataset's
  identity, since the same plan flown with other settings makes other data."""
  return hashlib.sha1(repr(cfg).encode()).hexdigest()[:12]


def shard_episodes(spec: corpus.DatasetSpec, shard: corpus.Shard, cfg: generate.GenConfig) -> Iterator[dict]:
  """The generator of one shard's episodes."""
  if spec.family == "exploration":
    return generate.exploration_triplets(shard.budget, seed=shard.seed, cfg=cfg)
  if cfg.branch_pairs:
    from data_pipeline import branch_contrast
    w = generate.world(generate._species(spec.domain), shard.tree_seed, cfg.env)
    return branch_contrast.contrast_episodes(spec.domain, w, shard.budget, shard.seed, cfg,
                                             source="branch_pairs", epsilon=cfg.benchmark_epsilon
                                             if spec.family == "benchmark" else None)
  if spec.family == "benchmark":
    return generate.benchmark_pairs(spec.config, shard.budget, seed=shard.seed, tree_seed=shard.tree_seed, cfg=cfg)
  if spec.config == "realgoal":
    return generate.realgoal_demonstrations(shard.budget, seed=shard.seed, cfg=cfg)
  return generate.demonstrations(spec.domain, shard.budget, seed=shard.seed, tree_seed=shard.tree_seed, cfg=cfg)


# ------------------------------------------------------------------------------------------ shard files
def _dedup_rows(value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(unique rows in first-seen order, int32 index with unique[index] == value). `np.unique(axis=0)` would
  sort the rows as a structured dtype of one field per byte (16k fields for a frame): profiled, that was 27% of
  a branch-pair build; a dictionary of each row's bytes does the same in linear time."""
  seen: dict[bytes, int] = {}
  index, first = np.empty(len(value), np.int32), []
  for t, row in enumerate(value):
    k = seen.setdefault(np.ascontiguousarray(row).tobytes(), len(seen))
    if k == len(first):
      first.append(t)
    index[t] = k
  return value[np.asarray(first, np.int64)], index


def save_shard(path: str, episodes: list[dict[str, Any]]) -> None:
  """Atomically writes episodes (numpy arrays + string metadata) as one uncompressed .npz."""
  arrays: dict[str, np.ndarray] = {"__episodes": np.asarray(len(episodes)),
                                   "__instances": np.asarray(sum(len(ep["action"]) for ep in episodes))}
  for k, ep in enumerate(episodes):
    for name, value in ep.items():
      key = f"e{k:05d}/{name}"
      if isinstance(value, str):
        arrays[key] = np.asarray(value)  # a unicode array, which loads without pickle
      elif name in _DEDUP_FIELDS:
        unique, index = _dedup_rows(np.asarray(value))
        arrays[key + "#unique"] = unique
        arrays[key + "#index"] = index
      else:
        arrays[key] = np.asarray(value)
  tmp = path + ".tmp"
  with open(tmp, "wb") as f:
    np.savez(f, **arrays)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def load_shard(path: str, family: str = "demonstrations") -> list[dict[str, Any]]:
  """The episodes of one shard, each validated; errors name the file and the episode index."""
  validate = schema.validate_triplets if family == "exploration" else schema.validate_episode
  try:
    with np.load(path, allow_pickle=False) as z:
      n = int(z["__episodes"])
      data = {k: z[k] for k in z.files}
  except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError) as e:
    raise ValueError(f"{path}: unreadable shard ({type(e).__name__}: {e}); delete it and rerun the build to "
                     f"regenerate it") from None
  episodes = []
  for k in range(n):
    prefix = f"e{k:05d}/"
    ep: dict[str, Any] = {}
    for key, value in data.items():
      if not key.startswith(prefix):
        continue
      name = key[len(prefix):]
      if name.endswith("#index"):
        continue
      if name.endswith("#unique"):
        name = name[:-len("#unique")]
        index = data.get(prefix + name + "#index")
        if index is None or (index.size and (index.min() < 0 or index.max() >= len(value))):
          raise ValueError(f"{path}: episode {k}: field {name!r} has a missing or out-of-range index")
        value = value[index]
      ep[name] = str(value) if value.dtype.kind == "U" else value
    try:
      validate(ep, where=f"{path}: episode {k}")
    except (TypeError, IndexError) as e:
      raise ValueError(f"{path}: episode {k}: malformed ({type(e).__name__}: {e})") from None
    episodes.append(ep)
  return episodes


def _shard_instances(path: str) -> int:
  try:
    with np.load(path, allow_pickle=False) as z:
      return int(z["__instances"])
  except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError) as e:
    raise ValueError(f"{path}: unreadable shard ({type(e).__name__}: {e}); delete it and rerun the build") from None


def _write_json_atomic(path: str, obj: Any) -> None:
  with open(path + ".tmp", "w") as f:
    json.dump(obj, f, indent=1)
  os.replace(path + ".tmp", path)


# ------------------------------------------------------------------------------------------ building
def _write(builder_cls, config: tfds_io.StepBuilderConfig, data_dir: str):
  # TFDS prints its "Downloading and preparing" lines to stdout; the CLI's stdout is one JSON line.
  with contextlib.redirect_stdout(sys.stderr):
    return tfds_io.build_step_dataset(builder_cls, config, data_dir)


def _dataset_dir(builder_cls, config_name: str, data_dir: str) -> str:
  return os.path.join(data_dir, builder_cls.name, config_name, str(builder_cls.VERSION))


def _result(dataset: str, path: str, t0: float, reused: bool) -> dict[str, Any]:
  with open(os.path.join(path, "metadata.json")) as f:
    table = json.load(f)["episodes"]
  n = int(sum(row["length"] for row in table))
  seconds = time.time() - t0
  return {"dataset": dataset, "instances": n, "episodes": len(table), "path": path, "seconds": round(seconds, 2),
          "instances_per_s": round(n / seconds, 2) if seconds > 0 and not reused else None, "reused": reused}


def _check_reusable(path: str, dataset: str, cfg_hash: str) -> None:
  """Refuses a complete dataset that another generator version or config built (it would be reused silently)."""
  meta_file = os.path.join(path, "metadata.json")
  try:
    with open(meta_file) as f:
      meta = json.load(f)
  except (OSError, ValueError) as e:
    raise ValueError(f"{path}: built dataset {dataset!r} has no readable metadata.json ({type(e).__name__}: {e}); "
                     f"rerun with --rebuild (build(..., rebuild=True)) to regenerate it") from None
  meta = meta if isinstance(meta, dict) else {}
  stored = {"generator_version": meta.get("generator_version"), "config_hash": meta.get("config_hash")}
  wanted = {"generator_version": GENERATOR_VERSION, "config_hash": cfg_hash}
  if stored != wanted:
    diff = ", ".join(f"{k} {stored[k]!r} (now {wanted[k]!r})" for k in wanted if stored[k] != wanted[k])
    raise ValueError(f"{path}: dataset {dataset!r} was built by another generator or config: {diff}; rerun with "
                     f"--rebuild (build(..., rebuild=True)) to delete and regenerate it, or build into another "
                     f"--data-dir")


def _generate_shards(dataset: str, spec: corpus.DatasetSpec, plan: list[corpus.Shard], shard_dir: str,
                     cfg: generate.GenConfig, progress: bool, header: dict) -> tuple[list[str], int]:
  os.makedirs(shard_dir, exist_ok=True)
  plan_file = os.path.join(shard_dir, "plan.json")
  if os.path.exists(plan_file):
    with open(plan_file) as f:
      old = json.load(f)
    if old != header:
      raise ValueError(f"{plan_file}: these shards were generated for another plan ({old}); delete {shard_dir} "
                       f"to regenerate")
  else:
    _write_json_atomic(plan_file, header)
  paths = [os.path.join(shard_dir, f"shard_{s.index:05d}.npz") for s in plan]
  total, generated = sum(s.budget for s in plan), 0
  with tqdm(total=total, desc=f"{dataset}: generate", unit="inst", disable=not progress) as bar:
    for shard, path in zip(plan, paths):
      if os.path.exists(path):  # whole by construction (atomic replace): resume after it
        got = _shard_instances(path)
        if got != shard.budget:
          raise ValueError(f"{path}: holds {got} instances, the plan says {shard.budget}; delete it to regenerate")
        bar.update(got)
        continue
      episodes = []
      for ep in shard_episodes(spec, shard, cfg):
        episodes.append(ep)
        bar.update(len(ep["action"]))
        generated += len(ep["action"])
      save_shard(path, episodes)
  return paths, generated


def build(dataset: str, scale: float = 0.05, data_dir: str = "data", *, seed: int = 0, source: str | None = None,
          shard_instances: int = corpus.SHARD_INSTANCES, progress: bool = True, keep_shards: bool = False,
          cfg: generate.GenConfig = generate.GenConfig(), rebuild: bool = False) -> dict[str, Any]:
  """Builds one dataset (or "all" generated ones); returns {instances, episodes, path, seconds, ...}.

  An existing complete dataset is reused when its generator version and config hash match; `rebuild`
  deletes it (and its cached shards) and generates it again."""
  t0 = time.time()
  if not progress:
    import tensorflow_datasets as tfds
    tfds.disable_progress_bar()
  if dataset == "all":
    results = [build(name, scale, data_dir, seed=seed, shard_instances=shard_instances, progress=progress,
                     keep_shards=keep_shards, cfg=cfg, rebuild=rebuild) for name in corpus.TRAINING + corpus.BENCHMARKS]
    return {"dataset": "all", "instances": sum(r["instances"] for r in results),
            "episodes": sum(r["episodes"] for r in results), "path": data_dir,
            "seconds": round(time.time() - t0, 2), "datasets": results}
  spec = corpus.spec(dataset)
  if spec.family == "user":
    return build_user(source, data_dir, rebuild=rebuild)
  builder_cls = builders.BUILDERS[spec.family]
  cfg = corpus.gen_config(dataset, cfg)
  cfg_hash = config_hash(cfg)
  config_name = corpus.config_name(dataset, scale, seed)
  path = _dataset_dir(builder_cls, config_name, data_dir)
  shard_dir = os.path.join(data_dir, "_shards", builder_cls.name, config_name)
  if rebuild:  # the dataset and its cached shards: shards of the old generator must not be resumed from
    shutil.rmtree(path, ignore_errors=True)
    shutil.rmtree(shard_dir, ignore_errors=True)
  if os.path.exists(os.path.join(path, "dataset_info.json")):
    _check_reusable(path, dataset, cfg_hash)
    return _result(dataset, path, t0, reused=True)
  plan = corpus.shard_plan(dataset, scale, seed, shard_instances)
  header = {"dataset": dataset, "scale": float(scale), "seed": int(seed), "generator_version": GENERATOR_VERSION,
            "config_hash": cfg_hash, "shards": [dataclasses.asdict(s) for s in plan]}
  paths, generated = _generate_shards(dataset, spec, plan, shard_dir, cfg, progress, header)

  def episodes():
    for p in paths:
      yield from load_shard(p, spec.family)

  extra = {"dataset": dataset, "scale": float(scale), "seed": int(seed), "domain": spec.domain,
           "paper_instances": spec.paper_instances, "generator_version": GENERATOR_VERSION,
           "config_hash": cfg_hash, "tree_seeds": sorted({s.tree_seed for s in plan})}
  config = tfds_io.StepBuilderConfig(name=config_name, description=spec.description, episodes_fn=episodes,
                                     extra_metadata=extra)
  builder = _write(builder_cls, config, data_dir)
  if not keep_shards:
    shutil.rmtree(shard_dir, ignore_errors=True)
    with contextlib.suppress(OSError):  # and the emptied _shards/<builder>/ parents, stopping at a non-empty one
      os.removedirs(os.path.dirname(shard_dir))
  return {**_result(dataset, builder.data_dir, t0, reused=False), "generated": generated}


def build_user(source: str | None, data_dir: str, *, skip_incomplete: bool = False,
               rebuild: bool = False) -> dict[str, Any]:
  """Builds the dataset of a directory of recorded episodes (docs/recorded_format.md); `rebuild` writes it
  again even when the same recordings were built before."""
  t0 = time.time()
  if not source:
    raise ValueError("the user dataset needs --source DIR (a directory of recorded episodes)")
  # Read and check every episode before TFDS starts, so a malformed directory fails fast with the file named.
  n = sum(len(ep["action"]) for ep in recorded.iter_recorded(source, skip_incomplete))
  stem = re.sub(r"[^A-Za-z0-9_]+", "_", os.path.basename(os.path.normpath(source))).strip("_") or "episodes"
  config_name = f"{stem}-{recorded.fingerprint(source, skip_incomplete)}"  # new recordings: a new dataset
  builder_cls = builders.UserEpisodes
  path = _dataset_dir(builder_cls, config_name, data_dir)
  if rebuild:
    shutil.rmtree(path, ignore_errors=True)
  if os.path.exists(os.path.join(path, "dataset_info.json")):
    return _result("user", path, t0, reused=True)
  config = tfds_io.StepBuilderConfig(
      name=config_name, description=f"recorded episodes from {os.path.abspath(source)}",
      episodes_fn=lambda: recorded.iter_recorded(source, skip_incomplete),
      extra_metadata={"dataset": "user", "source_dir": os.path.abspath(source), "instances": n})
  builder = _write(builder_cls, config, data_dir)
  return _result("user", builder.data_dir, t0, reused=False)
