"""The world model's frame VAE (64x85 frames -> standardised latents), trained first and frozen afterwards.

  broncho train --config experiments/vae.py:small,data_dir=data,scale=0.5 --workdir runs/vae_small

Variants (the argument before any comma): `paper` (8x down to 8x11x4, SDXL's layout, accelerator scale),
`small` (4x down to 16x22x4, a CPU run of ~20 minutes), `tiny` (tests). Further `key=value` pairs after commas
set data_dir and scale. Everything else is overridden with `--config.section.key=value` (lists as JSON).
The world model (experiments/world_model.py) reads this run's directory as its `vae_workdir`.
"""
from __future__ import annotations

import ml_collections

from broncho_jax import configs
from broncho_jax.configs import model_configs as vae_model
from broncho_jax.configs import inputs
from broncho_jax.configs.datasets import dataset_path


def parse_arg(arg: str | None) -> dict[str, str]:
  return configs.parse_config_arg(arg, {"data_dir": "data", "scale": "0.5"})


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  a = parse_arg(arg)
  variant, data_dir, scale = a["variant"], a["data_dir"], float(a["scale"])
  c = ml_collections.ConfigDict()
  c.task = "vae"
  c.seed = 0

  # Model: every VAEConfig field, plus the loss. KL weight per latent entry against L1 per pixel: small, so the
  # latent keeps the detail (a strong KL blurs reconstructions); it only keeps the posterior from collapsing
  # to a point. `latent_*` statistics are learned running averages (see models/vae.py).
  c.model = ml_collections.ConfigDict(vae_model.vae_config(variant).to_dict())
  c.model.kl_weight = 1e-4
  c.model.recon = "l1"

  # Input: single frames (history 0) of the phantom demonstrations, with the policy pipeline's augmentation
  # (photometric jitter, small affine, mirror): the VAE must represent whatever the world model will see.
  c.input = inputs.policy_input_config()
  c.input.kind = "policy"
  c.input.history = 0
  c.input.mixture = [{"name": "phantom_manual", "path": dataset_path("demos_phantom", scale, data_dir),
                      "weight": 1.0}]

  c.opt = ml_collections.ConfigDict({
      "name": "adamw", "lr": 1e-3, "weight_decay": 1e-4, "b1": 0.9, "b2": 0.999, "eps": 1e-8,
      "schedule": "cosine", "warmup_steps": 50, "final_lr_frac": 0.05, "clip_norm": 1.0, "ema_decay": 0.0,
      "steps_per_decay_unit": 1})
  # profile_steps [a, b]: a jax.profiler trace of steps a..b-1 under the work directory (train/accelerator.py).
  c.train = ml_collections.ConfigDict({"steps": 300, "log_every": 25, "eval_every": 150, "ckpt_every": 150,
                                       "keep": 2, "tensorboard": True, "async": True,
                                       "profile_steps": []})
  c.replicas = ml_collections.ConfigDict({"seeds": [], "lrs": []})
  # Reconstruction PSNR / SSIM on the validation trajectories of the training data.
  c.evals = ml_collections.ConfigDict({
      "val": {"mixture": list(c.input.mixture), "split": "val", "batch_size": 32},
  })

  if variant == "paper":
    c.input.batch_size = 64
    c.train.steps = 50_000
    c.opt.lr = 2e-4
    c.opt.warmup_steps = 1000
    c.train.log_every, c.train.eval_every, c.train.ckpt_every = 100, 5000, 5000
  elif variant == "small":
    c.input.batch_size = 16
  elif variant == "tiny":
    c.input.batch_size = 4
    c.train.steps = 2
    c.train.log_every, c.train.eval_every, c.train.ckpt_every = 1, 2, 2
    c.opt.warmup_steps = 1
    c.evals.val.batch_size = 4
    c.evals.val.max_batches = 1
  else:
    raise ValueError(f"unknown variant {variant!r}; use paper, small or tiny")
  return c
