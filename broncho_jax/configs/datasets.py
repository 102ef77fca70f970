"""The datasets by name: what each is, its paper budget, and where a build of it lives on disk.

Plain data and string arithmetic only (no generator, no TFDS), so that experiment configs can name their
datasets cheaply; data_pipeline/corpus.py turns a name into generation shards and data_pipeline/build.py
writes it (docs/datasets.md).
"""
from __future__ import annotations

import dataclasses
import os

from broncho_jax.formats.episode import SCHEMA_VERSION

PAPER_INSTANCES = {"phantom_manual": 2865, "phantom_synthetic": 8275, "phantom_realgoal": 1078,
                   "exvivo": 5414, "invivo": 16206}
PAPER_PHANTOM_TOTAL = 12218
BENCHMARK_INSTANCES = 2000
SHARD_INSTANCES = 2048


# The recovery + goal-relabel generation (data_pipeline/relabel.py) that demos_phantoms_relabel and its dense
# twin share: 30% of due switches missed, 30% of flights relabelled toward the next subgoal, 4 other targets.
RELABEL_OVERRIDES = (("miss_switch", 0.3), ("relabel_next_goal", 0.3), ("relabel_other_targets", 4))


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
                gen_overrides=RELABEL_OVERRIDES),
    DatasetSpec("demos_phantoms_dense", "demonstrations", "phantoms_dense", "phantom",
                PAPER_INSTANCES["phantom_manual"],
                "ours, the reference agent's corpus: demos_phantoms_relabel's flights and relabels with 2048 "
                "instances per tree (a batch of 16 flights yields ~3,000 states; 256-instance shards keep a tenth "
                "of what they fly), so the simulator's time goes into kept states",
                shard_instances=2048, phantom_family=True,
                gen_overrides=RELABEL_OVERRIDES),
    DatasetSpec("demos_phantoms_branches", "demonstrations", "phantoms_branches", "phantom",
                PAPER_INSTANCES["phantom_manual"],
                "ours: branch-contrast pairs in the training phantoms (data_pipeline/branch_contrast.py): one frame "
                "near a bifurcation with each child's subgoal view and the label toward it, where the labels differ",
                shard_instances=256, phantom_family=True, gen_overrides=(("branch_pairs", 1),)),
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
    DatasetSpec("benchmark_branches_heldout", "benchmark", "branches_heldout", "phantom", BENCHMARK_INSTANCES,
                "branch choice on the separate phantom (seed 1000): branch-contrast pairs, scored by "
                "metrics.offline.branch_choice", gen_overrides=(("branch_pairs", 1),)),
    DatasetSpec("benchmark_invivo_heldout", "benchmark", "invivo_heldout", "invivo", BENCHMARK_INSTANCES,
                "in vivo-domain benchmark on held-out porcine trees 200-201"),
    DatasetSpec("user", "user", "user", "", None, "a directory of recorded episodes (docs/recorded_format.md)"),
)}
TRAINING = ("demos_phantom", "explore_phantom", "realgoal_phantom", "demos_exvivo", "demos_invivo")
BENCHMARKS = ("benchmark_phantom_heldout", "benchmark_invivo_heldout")

# TFDS builder names per dataset family (data_pipeline/builders.py names its builders from this table); the
# builder version is the step schema's.
BUILDER_NAMES = {"demonstrations": "broncho_demonstrations", "benchmark": "broncho_benchmark",
                 "user": "broncho_user_episodes", "exploration": "broncho_exploration",
                 "synthetic": "broncho_synthetic"}


def spec(name: str) -> DatasetSpec:
  if name not in DATASETS:
    raise ValueError(f"unknown dataset {name!r}; valid: {sorted(DATASETS)} (or 'all')")
  return DATASETS[name]


def check_scale(scale: float) -> float:
  scale = float(scale)
  if not 0.0 < scale <= 100.0:
    raise ValueError(f"scale must be in (0, 100], got {scale}")
  return scale


def instances(name: str, scale: float) -> int:
  """Instance budget of one dataset at `scale` (the paper's count times scale, rounded, at least 1)."""
  s = spec(name)
  if s.paper_instances is None:
    raise ValueError(f"{name}: user data has no budget (it holds what was recorded)")
  return max(1, int(round(s.paper_instances * check_scale(scale))))


def corpus_budgets(scale: float) -> dict[str, int]:
  """Every generated dataset's budget at `scale`, plus the phantom total as the paper reports it."""
  out = {name: instances(name, scale) for name in TRAINING + BENCHMARKS}
  out["phantom_total"] = out["demos_phantom"] + out["explore_phantom"] + out["realgoal_phantom"]
  return out


def config_name(name: str, scale: float, seed: int) -> str:
  """Builder config name: the dataset's config stem plus scale and seed, so builds never collide."""
  s = spec(name)
  scale_tag = f"{check_scale(scale):.6g}".replace(".", "p")
  return f"{s.config}-scale{scale_tag}-seed{int(seed)}"


def dataset_path(dataset: str, scale: float, data_dir: str, seed: int = 0) -> str:
  """Where `broncho data build --dataset D --scale S --data-dir DIR` writes (or wrote) a generated dataset."""
  s = spec(dataset)
  if s.family == "user":
    raise ValueError("user datasets are named after their source directory; use build_user's returned path")
  return os.path.join(data_dir, BUILDER_NAMES[s.family], config_name(dataset, scale, seed), SCHEMA_VERSION)
