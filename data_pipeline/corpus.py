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

from data_pipeline import generate

PAPER_INSTANCES = {"phantom_manual": 2865, "phantom_synthetic": 8275, "phantom_realgoal": 1078,
                   "exvivo": 5414, "invivo": 16206}
PAPER_PHANTOM_TOTAL = 12218
BENCHMARK_INSTANCES = 2000
SHARD_INSTANCES = 2048


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
  name: str                     # the CLI's --dataset
  family: str                   # demonstrations | exploration | benchmark | user
  config: str                   # builder config stem
  domain: str
  paper_instances: int | None   # instances at scale 1 (None: user data, as recorded)
  description: str
  shard_instances: int | None = None  # instances per generation shard (None: SHARD_INSTANCES); each shard of a
                                      # multi-tree dataset flies its own tree
  phantom_family: bool = False        # shards fly the training phantoms (generate.phantom_family_seed)
  gen_overrides: tuple[tuple[str, float], ...] = ()  # GenConfig fields this dataset sets (part of its identity)


DATASETS: dict[str, DatasetSpec] = {s.name: s for s in (
    DatasetSpec("demos_phantom", "demonstrations", "phantom", "phantom", PAPER_INSTANCES["phantom_manual"],
                "expert demonstrations in the phantom toward virtual subgoals"),
    DatasetSpec("demos_phantoms", "demonstrations", "phantoms", "phantom", PAPER_INSTANCES["phantom_manual"],
                "ours: expert demonstrations in a family of training phantoms (human trees 1, 2, ...; one tree per "
                "256-instance shard), so an agent can generalise to the held-out phantom's anatomy",
                shard_instances=256, phantom_family=True),
    DatasetSpec("demos_phantoms_recovery", "demonstrations", "phantoms_recovery", "phantom",
                PAPER_INSTANCES["phantom_manual"],
                "ours: demos_phantoms with 30% of due subgoal switches missed, so the data holds overshoot states "
                "labelled switch (recovery from a late switch, which closed-loop flights meet and timely-only "
                "demonstrations never show)",
                shard_instances=256, phantom_family=True, gen_overrides=(("miss_switch", 0.3),)),
    DatasetSpec("demos_phantoms_relabel", "demonstrations", "phantoms_relabel", "phantom",
                PAPER_INSTANCES["phantom_manual"],
                "ours: demos_phantoms_recovery plus goal-relabelled copies of the flown states (relabel.py): "
                "toward the next subgoal (30% of flights) and toward 4 other targets where the routes part, so "
                "switching and the turn at a bifurcation must follow the goal image",
                shard_instances=256, phantom_family=True,
                gen_overrides=(("miss_switch", 0.3), ("relabel_next_goal", 0.3), ("relabel_other_targets", 4))),
    DatasetSpec("explore_phantom", "exploration", "phantom", "phantom", PAPER_INSTANCES["phantom_synthetic"],
                "random exploration triplets in the phantom (source of the CycleGAN synthetic instances)"),
    DatasetSpec("realgoal_phantom", "demonstrations", "realgoal", "phantom", PAPER_INSTANCES["phantom_realgoal"],
                "phantom demonstrations whose goal is a real-style frame"),
    DatasetSpec("demos_exvivo", "demonstrations", "exvivo", "exvivo", PAPER_INSTANCES["exvivo"],
                "expert demonstrations in ex vivo porcine lungs (tissue look, mucus, blood, bubbles)"),
    DatasetSpec("demos_invivo", "demonstrations", "invivo", "invivo", PAPER_INSTANCES["invivo"],
                "expert demonstrations in vivo (porcine, respiration, specular, mucus, blood, bubbles)"),
    DatasetSpec("benchmark_phantom_heldout", "benchmark", "phantom_heldout", "phantom", BENCHMARK_INSTANCES,
                "offline benchmark on the separate phantom (seed 1000): pairs with 1-4 acceptable actions"),
    DatasetSpec("benchmark_invivo_heldout", "benchmark", "invivo_heldout", "invivo", BENCHMARK_INSTANCES,
                "in vivo-domain benchmark on held-out porcine trees 200-201"),
    DatasetSpec("user", "user", "user", "", None, "a directory of recorded episodes (docs/recorded_format.md)"),
)}
TRAINING = ("demos_phantom", "explore_phantom", "realgoal_phantom", "demos_exvivo", "demos_invivo")
BENCHMARKS = ("benchmark_phantom_heldout", "benchmark_invivo_heldout")


@dataclasses.dataclass(frozen=True)
class Shard:
  index: int
  budget: int       # instances this shard generates
  seed: int         # its own generation seed
  tree_seed: int    # the tree it flies in


def spec(name: str) -> DatasetSpec:
  if name not in DATASETS:
    raise ValueError(f"unknown dataset {name!r}; valid: {sorted(DATASETS)} (or 'all')")
  return DATASETS[name]


def gen_config(name: str, base: generate.GenConfig = generate.GenConfig()) -> generate.GenConfig:
  """The generator settings dataset `name` is built with: `base` plus the dataset's own overrides."""
  return dataclasses.replace(base, **dict(spec(name).gen_overrides))


def _check_scale(scale: float) -> float:
  scale = float(scale)
  if not 0.0 < scale <= 100.0:
    raise ValueError(f"scale must be in (0, 100], got {scale}")
  return scale


def instances(name: str, scale: float) -> int:
  """Instance budget of one dataset at `scale` (the paper's count times scale, rounded, at least 1)."""
  s = spec(name)
  if s.paper_instances is None:
    raise ValueError(f"{name}: user data has no budget (it holds what was recorded)")
  return max(1, int(round(s.paper_instances * _check_scale(scale))))


def corpus_budgets(scale: float) -> dict[str, int]:
  """Every generated dataset's budget at `scale`, plus the phantom total as the paper reports it."""
  out = {name: instances(name, scale) for name in TRAINING + BENCHMARKS}
  out["phantom_total"] = out["demos_phantom"] + out["explore_phantom"] + out["realgoal_phantom"]
  return out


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


def config_name(name: str, scale: float, seed: int) -> str:
  """Builder config name: the dataset's config stem plus scale and seed, so builds never collide."""
  s = spec(name)
  scale_tag = f"{_check_scale(scale):.6g}".replace(".", "p")
  return f"{s.config}-scale{scale_tag}-seed{int(seed)}"
