"""The input sections of training configs (`config.input`) and the augmentation strengths they carry.

Plain ConfigDicts and a dataclass, apart from grain and OpenCV, so that loading a config costs no input
pipeline (docs/architecture.md); data_pipeline/pipeline.py and unpaired_input.py build the pipelines that
read these sections, and data_pipeline/augment.py applies AugmentParams.
"""
from __future__ import annotations

import dataclasses

import ml_collections
from ml_collections import config_dict


@dataclasses.dataclass(frozen=True)
class AugmentParams:
  """Strengths (0 disables a term). Photometric terms are half-widths of uniform draws."""
  brightness: float = 0.08      # additive, fraction of full scale
  contrast: float = 0.15        # multiplicative about the frame mean: 1 +- contrast
  saturation: float = 0.15      # blend with luma: 1 +- saturation
  gamma: float = 0.15           # exponent exp(+-gamma)
  rotate_deg: float = 3.0
  scale: float = 0.03           # zoom 1 +- scale
  translate_px: float = 2.0     # at 85x64
  hflip_p: float = 0.5
  # Off by default: bronchoscopy keeps anterior up (the trachea's membranous wall below), so an up-down mirror
  # makes views the robot never sees, while a left-right mirror stays a plausible (mirrored) airway.
  vflip_p: float = 0.0
  affine_goal: bool = False

  @classmethod
  def from_config(cls, cfg) -> "AugmentParams":
    return cls(**{f.name: type(f.default)(cfg[f.name]) for f in dataclasses.fields(cls) if f.name in cfg})


def policy_input_config() -> ml_collections.ConfigDict:
  """The input section of a training config (`config.input`), with the defaults trainers start from."""
  c = ml_collections.ConfigDict()
  c.kind = "policy"              # "policy": (history, goal) -> action; "world_model": context/future windows
  # Mixture components: {name, path (a built step dataset directory), weight}; the paper's kinds are
  # phantom_manual, phantom_synthetic, real_goal, exvivo, invivo. Ablations are weight changes; weight 0 drops
  # a component. As a flag: --config.input.mixture='[{"name": ..., "path": ..., "weight": 1}]'.
  c.mixture = [{"name": "phantom_manual", "path": "", "weight": 1.0}]
  c.batch_size = 32              # rows per batch on each host (global batch = batch_size * process count)
  c.history = 1                  # P: past frames per policy example (P+1 frames, oldest first)
  c.context = 1                  # world model: h (h+1 context frames)
  c.horizon = 5                  # world model: K future frames and K executed actions
  c.val_fraction = 0.1           # share of trajectories (not steps) held out as validation
  c.split_salt = ""              # change to draw a different trajectory split
  c.seed = 0                     # shuffle and augmentation seed (a run's config.seed by default)
  c.shuffle = True
  c.num_epochs = config_dict.placeholder(int)   # None: repeat forever (trainers count steps)
  c.workers = 0                  # grain mp_prefetch processes; 0 was fastest on a 2-core CPU
  c.worker_buffer = 2            # batches buffered per worker
  c.read_threads = 2             # threads computing batches in each process (OpenCV releases the GIL)
  c.read_buffer = 8              # batches prefetched by those threads
  c.shard_index = config_dict.placeholder(int)  # None: jax.process_index()
  c.shard_count = config_dict.placeholder(int)  # None: jax.process_count()
  c.augment = ml_collections.ConfigDict({"enabled": True, **AugmentParams().__dict__})
  return c


def unpaired_input_config() -> ml_collections.ConfigDict:
  """The input section of a CycleGAN config (`config.input`)."""
  c = ml_collections.ConfigDict()
  c.real = [{"path": "", "field": "pre/image", "unique": False, "render": ""}]
  c.virtual = [{"path": "", "field": "observation/goal", "unique": True, "render": ""}]
  c.split = "train"              # side of the trajectory split the frames come from ("all" for everything)
  c.val_fraction = 0.1
  c.split_salt = ""
  c.batch_size = 1               # Zhu et al. train with batch 1
  c.seed = 0
  c.flip = True                  # random horizontal flips (the reference's --no_flip off)
  c.read_threads = 1             # frames are in memory: a batch is a gather, one thread is plenty
  c.read_buffer = 4
  return c
