"""The action-conditioned latent video DiT (IRASim layout) over a frozen VAE: the world-model critic's model.

  broncho train --config experiments/vae.py:small,data_dir=data,scale=0.5 --workdir runs/vae_small
  broncho train --config experiments/world_model.py:small,data_dir=data,scale=0.5,vae_workdir=runs/vae_small \
      --workdir runs/wm_small

Variants (the argument before any comma): `paper` (1 context frame + 15 future frames, as the paper's
Fig. S17, a DiT-B-sized model at accelerator scale), `small` (1 context + 5 future frames, the critic's
5-step rollout, a CPU run of ~20 minutes), `tiny` (tests). Further `key=value` pairs after commas set
data_dir, scale and vae_workdir (the trained `vae` run), and explore_dir / explore_scale to add the random
exploration dataset (explore_phantom) to the mixture. Everything else: `--config.section.key=value`.
"""
from __future__ import annotations

import ml_collections

from broncho_jax import configs
from broncho_jax.configs import model_configs as dit_model
from broncho_jax.configs.datasets import dataset_path


def parse_arg(arg: str | None) -> dict[str, str]:
  return configs.parse_config_arg(arg, {"data_dir": "data", "scale": "0.5", "vae_workdir": "", "explore_dir": "",
                                        "explore_scale": "0.2"})


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  a = parse_arg(arg)
  variant, data_dir, scale = a["variant"], a["data_dir"], float(a["scale"])
  if variant not in ("paper", "small", "tiny"):
    raise ValueError(f"unknown variant {variant!r}; use paper, small or tiny")
  c = ml_collections.ConfigDict()
  c.task = "dit"
  c.seed = 0

  # Model: every DiTConfig field. latent_shape is read from the VAE run (left empty here); the window length
  # h+1+K must fit max_frames. action_drop_prob: IRASim trains 10% of windows without actions.
  horizon = {"paper": 15, "small": 5, "tiny": 2}[variant]
  # The warp prior's schedule fields are left out: the dit task fills them from `diffusion` below.
  c.model = ml_collections.ConfigDict({k: v for k, v in dit_model.dit_config(variant, max_frames=horizon + 1)
                                       .to_dict().items() if not k.startswith("warp_") or k == "warp_prior"})
  c.model.latent_shape = []
  c.model.vae_workdir = a["vae_workdir"]
  c.model.action_drop_prob = 0.1 if variant == "paper" else 0.0
  # Actions enter the conditioning at the timestep embedding's O(1) scale, not DiT's 0.02 class-table init: at
  # 0.02 the small CPU run (600 steps) learned to ignore its actions (shuffled-action val loss within 0.1%);
  # at 1.0 the same run's shuffled-action loss was clearly higher.
  c.model.action_embed_std = 1.0
  # warp_prior (off): predict each future latent as the shift-last warp of the last context latent plus a
  # learned correction (models/warp_prior.py), so the untrained model already rolls out the geometry. Train it
  # with loss_space "x0": the epsilon loss weights a clean-latent error by SNR(t) (diffusion.x0_loss says why).
  c.model.loss_space = "eps"

  # Diffusion: Ho et al.'s linear schedule (IRASim's), epsilon prediction.
  c.diffusion = ml_collections.ConfigDict({"num_timesteps": 1000, "beta_start": 1e-4, "beta_end": 0.02})

  # Input: windows of h+1 context and K future frames with the K executed actions, from the expert flights
  # (their perturbed steps execute other actions than the label, which is what teaches action dependence).
  c.input = ml_collections.ConfigDict({
      "mixture": [{"name": "phantom_manual", "path": dataset_path("demos_phantom", scale, data_dir), "weight": 1.0}],
      "context": 0,            # h: the paper's critic conditions on one frame
      "horizon": horizon,      # K
      "batch_size": 8,
      "val_fraction": 0.1, "split_salt": "",
      "mirror_p": 0.5,         # draw the left-right mirrored window (LEFT<->RIGHT swapped) half the time
      "encode_batch": 64, "read_threads": 1,
  })

  # IRASim: AdamW 1e-4, clip 0.1, EMA 0.9999 (paper); the CPU run is too short for a slow EMA.
  c.opt = ml_collections.ConfigDict({
      "name": "adamw", "lr": 5e-4, "weight_decay": 0.0, "b1": 0.9, "b2": 0.999, "eps": 1e-8,
      "schedule": "cosine", "warmup_steps": 50, "final_lr_frac": 0.1, "clip_norm": 1.0, "ema_decay": 0.0,
      "steps_per_decay_unit": 1})
  # profile_steps [a, b]: a jax.profiler trace of steps a..b-1 under the work directory (train/accelerator.py).
  c.train = ml_collections.ConfigDict({"steps": 600, "log_every": 25, "eval_every": 300, "ckpt_every": 300,
                                       "keep": 2, "tensorboard": True, "async": True,
                                       "profile_steps": []})
  c.replicas = ml_collections.ConfigDict({"seeds": [], "lrs": []})
  # Validation epsilon loss with the true and with another window's actions (action sensitivity).
  c.evals = ml_collections.ConfigDict({"val": {"split": "val", "batch_size": 16,
                                               "mixture": list(c.input.mixture)}})
  if a["explore_dir"]:
    # Random exploration rollouts (explore_phantom): every action equally often, from states off the expert's
    # path, which is where a critic has to tell candidate actions apart.
    explore = {"name": "phantom_explore", "weight": 1.0,
               "path": dataset_path("explore_phantom", float(a["explore_scale"]), a["explore_dir"])}
    c.input.mixture = list(c.input.mixture) + [explore]
    c.evals.val_explore = {"split": "val", "batch_size": 16, "mixture": [explore]}

  if variant == "paper":
    c.input.batch_size = 64
    c.opt.lr, c.opt.clip_norm, c.opt.ema_decay, c.opt.warmup_steps = 1e-4, 0.1, 0.9999, 1000
    c.train.steps = 100_000
    c.train.log_every, c.train.eval_every, c.train.ckpt_every = 100, 5000, 5000
  elif variant == "tiny":
    c.input.batch_size = 2
    c.input.encode_batch = 8
    c.train.steps = 2
    c.train.log_every, c.train.eval_every, c.train.ckpt_every = 1, 2, 2
    c.opt.warmup_steps = 1
    c.evals.val.batch_size = 2
    c.evals.val.max_batches = 1
  return c
