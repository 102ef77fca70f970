"""CycleGAN between real-style and virtual-style frames (the paper's style-transfer-augmented generation).

  broncho data build --dataset explore_phantom --scale 0.5 --data-dir data
  broncho data build --dataset demos_phantom --scale 0.5 --data-dir data
  broncho train --config experiments/cyclegan.py:small,data_dir=data,scale=0.5 --workdir runs/cyclegan_small

then the synthetic instances and the quality check (see data_pipeline/synthesis.py and
broncho_jax/eval/style_transfer.py).

Variants (the argument before any comma): `paper` (Zhu et al.: 9 residual blocks, 64 filters, batch 1,
200 epochs of which the last 100 decay linearly; accelerator scale), `small` (6 blocks, 16 filters, CPU),
`tiny` (tests). `key=value` pairs after commas: data_dir / scale (the exploration triplets: the real frames),
demos_dir / demos_scale (the demonstrations: the virtual frames; default the same as the former), virtual
(`demos` | `explore`: where the virtual frames' poses come from, see below).

Data: real = pre-action frames of the exploration triplets (train side of the trajectory split); virtual =
the demonstrations' subgoal views plus virtual views rendered at the demonstrations' scope poses (unpaired:
never at a pose of a real training frame). With `virtual=explore` the virtual frames are instead rendered at the
exploration poses of the train side, drawn independently of the real frames (still unpaired: no batch pairs a real
frame with its own view), so both domains share one pose distribution -- wall contacts and off-axis views that
expert demonstrations never show; with mismatched distributions a CycleGAN also learns to change the geometry.
Held-out exploration trajectories judge the translation either way.
"""
from __future__ import annotations

import dataclasses

import ml_collections

from broncho_jax import configs
from broncho_jax.configs import model_configs as cyclegan_model
from broncho_jax.configs import inputs
from broncho_jax.configs.datasets import dataset_path


def parse_arg(arg: str | None) -> dict[str, str]:
  out = configs.parse_config_arg(arg, {"data_dir": "data", "scale": "0.5", "demos_dir": "", "demos_scale": "",
                                       "virtual": "demos"})
  if out["virtual"] not in ("demos", "explore"):
    raise ValueError(f"virtual must be 'demos' or 'explore', got {out['virtual']!r}")
  out["demos_dir"] = out["demos_dir"] or out["data_dir"]
  out["demos_scale"] = out["demos_scale"] or out["scale"]
  return out


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  a = parse_arg(arg)
  variant = a["variant"]
  explore = dataset_path("explore_phantom", float(a["scale"]), a["data_dir"])
  demos = dataset_path("demos_phantom", float(a["demos_scale"]), a["demos_dir"])
  c = ml_collections.ConfigDict()
  c.task = "cyclegan"
  c.seed = 0

  # Model: every CycleGANConfig field (lambda_cycle 10, identity 0.5 x lambda, 50-image pools).
  c.model = ml_collections.ConfigDict(dataclasses.asdict(cyclegan_model.cyclegan_config(variant)))

  c.input = inputs.unpaired_input_config()
  c.input.real = [{"path": explore, "field": "pre/image", "unique": False, "render": ""}]
  if a["virtual"] == "demos":
    c.input.virtual = [{"path": demos, "field": "observation/goal", "unique": True, "render": ""},
                       {"path": demos, "field": "observation/pose", "unique": False, "render": "virtual"}]
  else:
    c.input.virtual = [{"path": explore, "field": "pre/pose", "unique": False, "render": "virtual"}]

  # Zhu et al.: Adam(2e-4, b1 0.5), constant for n_epochs then linear to 0 over n_epochs_decay (equal halves).
  # No clipping (global-norm clipping would couple the generator and discriminator updates), no decay.
  c.opt = ml_collections.ConfigDict({
      "name": "adam", "lr": 2e-4, "b1": 0.5, "b2": 0.999, "eps": 1e-8, "weight_decay": 0.0,
      "schedule": "linear_decay", "decay_start_frac": 0.5, "warmup_steps": 0, "clip_norm": 0.0,
      "ema_decay": 0.0, "steps_per_decay_unit": 1})
  # profile_steps [a, b]: a jax.profiler trace of steps a..b-1 under the work directory (train/accelerator.py).
  c.train = ml_collections.ConfigDict({"steps": 2000, "log_every": 50, "eval_every": 500, "ckpt_every": 500,
                                       "keep": 2, "tensorboard": True, "async": True,
                                       "profile_steps": []})
  c.replicas = ml_collections.ConfigDict({"seeds": [], "lrs": []})
  # Translated vs true virtual view (SSIM) on held-out exploration trajectories, during training.
  c.evals = ml_collections.ConfigDict({"style": {"path": explore, "n": 64, "split": "val", "batch_size": 16}})

  if variant == "paper":
    c.input.batch_size = 1
    c.train.steps = 200 * 7450       # 200 epochs of the 7,450 train-side real frames of explore_phantom at scale 1
    c.train.eval_every = c.train.ckpt_every = 7450 * 5
    c.evals.style.n = 512
  elif variant == "small":
    c.input.batch_size = 1           # as the reference; batch 4 was no faster per image on this 2-core CPU
    c.train.steps = 1500             # ~20 min on a shared 2-core CPU
    c.train.eval_every = 500
    c.train.ckpt_every = 500
    c.train.log_every = 25
  elif variant == "tiny":
    c.input.batch_size = 2
    c.train.steps = 4
    c.train.log_every, c.train.eval_every, c.train.ckpt_every = 2, 4, 2
    c.evals.style.n = 4
    c.evals.style.batch_size = 4
  else:
    raise ValueError(f"unknown variant {variant!r}; use paper, small or tiny")
  return c


def sweep() -> list[dict]:
  """Loss-weight ablations: cycle weight and identity weight (Zhu et al. sec. 5.2 style)."""
  return [{"model.lambda_cycle": lc, "model.lambda_identity": li} for lc in (5.0, 10.0) for li in (0.0, 0.5)]
