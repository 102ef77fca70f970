"""The corpus at any scale: the paper's instance counts -> per-dataset instance budgets -> generation shards.

The paper's training corpus (an "instance" is one labelled step: observation, virtual target, action):
12,218 phantom = 2,865 manual expert demonstrations + 8,275 synthetic style-transferred + 1,078 real-goal;
5,414 ex vivo; 16,206 in vivo. Here each part is one dataset and `scale` multiplies every count, so any
fraction keeps the paper's composition (rounded, at least one instance each):

| dataset                     | builder / config                 | instances at scale 1 |
|-----------------------------|----------------------------------|----------------------|
| demos_phantom               | broncho_demonstrations/phantom   | 2,865                |
| demos_phantoms              | broncho_demonstrations/phantoms  | 2,865 (ours: the same budget across training phantoms) |
| demos_phantoms_recovery     | broncho_demonstrations/phantoms_recovery | 2,865 (ours: demos_phantoms + missed switches) |
| demos_phantoms_relabel      | broncho_demonstrations/phantoms_relabel | 2,865 (ours: recovery + goal-relabelled states) |
| explore_phantom             | broncho_exploration/phantom      | 8,275 (one triplet per synthetic instance; CycleGAN later) |
| realgoal_phantom            | broncho_demonstrations/realgoal  | 1,078                |
| demos_exvivo                | broncho_demonstrations/exvivo    | 5,414                |
| demos_invivo                | broncho_demonstrations/invivo    | 16,206               |
| benchmark_phantom_heldout   | broncho_benchmark/phantom_heldout| 2,000 (our choice; the paper gives no size) |
| benchmark_invivo_heldout    | broncho_benchmark/invivo_heldout | 2,000 (our choice)   |
| user                        | broncho_user_episodes/<dir>      | whatever was recorded |

A dataset is generated in shards of at most `SHARD_INSTANCES` instances; each shard has its own seed (from
the build seed, the dataset name and the shard index, so shards are independent and a resumed build makes
the same data) and, for the porcine domains, its own tree (`generate.training_tree_seed`).
"""
from __future__ import annotations

import dataclasses
import zlib

import numpy as np

# The dataset table and budgets are plain data, kept with the configs so that experiments can name datasets
# without importing the generator (docs/architecture.md); re-exported here for the builders and the CLI.
from broncho_jax.configs.datasets import (BENCHMARK_INSTANCES, BENCHMARKS, DATASETS, PAPER_INSTANCES,  # noqa: F401
                                          PAPER_PHANTOM_TOTAL, SHARD_INSTANCES, TRAINING, DatasetSpec,
                                          config_name, corpus_budgets, instances, spec)
from data_pipeline import generate


@dataclasses.dataclass(frozen=True)
class Shard:
  index: int
  budget: int       # instances this shard generates
  seed: int         # its own generation seed
  tree_seed: int    # the tree it flies in


def gen_config(name: str, base: generate.GenConfig = generate.GenConfig()) -> generate.GenConfig:
  """The generator settings dataset `name` is built with: `base` plus the dataset's own overrides."""
  return dataclasses.replace(base, **dict(spec(name).gen_overrides))


def shard_seed(seed: int, name: str, index: int) -> int:
  # SeedSequence mixes the three integers; 31 bits keep it a valid seed for jax.random.key and numpy alike.
  state = np.random.SeedSequence([int(seed), zlib.crc32(name.encode()), int(index)]).generate_state(1)[0]
  return int(state) & 0x7FFFFFFF


def shard_plan(name: str, scale: float, seed: int = 0, shard_instances: int = SHARD_INSTANCES) -> list[Shard]:
  """The shards that generate dataset `name` at `scale`: budgets summing to `instances(name, scale)`."""
  s, total = spec(name), instances(name, scale)
  shard_instances = s.shard_instances or shard_instances
  if shard_instances < 1:
    raise ValueError(f"shard_instances must be >= 1, got {shard_instances}")
  shards = []
  for i, start in enumerate(range(0, total, shard_instances)):
    if s.family == "benchmark":
      tree = generate.eval_tree_seed(s.config, i)
    elif s.phantom_family:
      tree = generate.phantom_family_seed(i)
    else:
      tree = generate.training_tree_seed(s.domain, i)
    shards.append(Shard(i, min(shard_instances, total - start), shard_seed(seed, name, i), tree))
  return shards
