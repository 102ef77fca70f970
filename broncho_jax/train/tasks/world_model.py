"""The world model's two training tasks on the shared trainer: the frame VAE (`vae`), then the DiT (`dit`).

`vae`: frames of the step datasets (the policy pipeline with no history: one observation per step, with its
augmentation), L1 reconstruction + a small KL term; evaluated by reconstruction PSNR and SSIM
(`broncho_jax.metrics.ssim`, scikit-image's definition) on the validation trajectories.

`dit`: a trained VAE run (`config.model.vae_workdir`) is restored and frozen; every frame of the training
split is encoded once up front (`data_pipeline.world_model_input` says why that beats encoding in the step on a
CPU) and windows of latents are drawn from memory. Loss: the paper's L_diff, epsilon MSE on the future frames
only, with the clean context at timestep 0. Evaluation: the validation epsilon loss at fixed (seeded) noise
and timesteps, and the same loss with each window's actions replaced by another window's (a world model that
ignores its actions scores the same on both: the known failure this measures).
"""
from __future__ import annotations

import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.models import diffusion
from broncho_jax.models import dit as dit_lib, vae as vae_lib
from broncho_jax.metrics.ssim import ssim_batch
from broncho_jax.train import distributed


class VAETask:
  name = "vae"
  kl_weight, recon = 1e-4, "l1"

  def build_model(self, config, rngs: nnx.Rngs) -> nnx.Module:
    # The trainer builds the model before it traces the loss: loss settings are read from the config here.
    self.kl_weight = float(config.model.get("kl_weight", self.kl_weight))
    self.recon = str(config.model.get("recon", self.recon))
    return vae_lib.VAE(vae_lib.VAEConfig.from_dict(config.model), rngs=rngs)

  def loss(self, model, batch, rng, train: bool):
    return vae_lib.vae_loss(model, _frames(batch), rng, kl_weight=self.kl_weight, recon=self.recon,
                            update_stats=train)

  def eval_outputs(self, model, batch) -> dict:
    x = jnp.asarray(_frames(batch), jnp.float32) / 255.0
    x_hat = model.decode(model.encode(x))
    return {"psnr": vae_lib.psnr(x_hat, x), "ssim": ssim_batch(x_hat, x)}

  def train_iterator(self, config, local_batch: int, process_index: int, process_count: int):
    from data_pipeline import pipeline
    return iter(pipeline.make_pipeline(_frame_input(config, local_batch, process_index, process_count), train=True))

  def evaluate(self, config, eval_fn) -> dict:
    """eval/<name>/{psnr, ssim, n} over each config.evals entry's frames (validation trajectories)."""
    from data_pipeline import pipeline
    out = {}
    for name, ev in config.get("evals", {}).items():
      cfg = _frame_input(config, int(ev.get("batch_size", config.input.batch_size)), jax.process_index(),
                         jax.process_count())
      cfg.mixture = list(ev.get("mixture", cfg.mixture))
      try:
        batches = pipeline.make_pipeline(cfg, train=False, split=ev.get("split", "val"))
      except ValueError as e:  # a tiny corpus whose trajectories all fell on the train side
        logging.warning("skipping eval %s: %s", name, e)
        continue
      psnrs, ssims, valids = [], [], []
      for i, batch in enumerate(batches):
        if ev.get("max_batches") and i >= int(ev.max_batches):
          break
        res = eval_fn({"obs": batch["obs"]})
        psnrs.append(np.asarray(res["psnr"]))
        ssims.append(np.asarray(res["ssim"]))
        valids.append(batch["valid"])
      if psnrs:
        # Every process's share (padded to equal lengths), so the scores are of the whole split.
        psnr, ssim, valid = distributed.gather_hosts(tuple(np.concatenate(x) for x in (psnrs, ssims, valids)))
        out.update({f"eval/{name}/psnr": float(np.mean(psnr[valid])), f"eval/{name}/ssim": float(np.mean(ssim[valid])),
                    f"eval/{name}/n": int(valid.sum())})
    return out


def _frames(batch) -> jax.Array:
  obs = batch["obs"]
  return obs[:, -1] if obs.ndim == 5 else obs   # policy batches carry (B, P+1, ...) histories; P = 0 here


def _frame_input(config, local_batch, process_index, process_count):
  import copy
  cfg = copy.deepcopy(config.input)
  cfg.kind, cfg.history = "policy", 0
  cfg.batch_size, cfg.seed = int(local_batch), int(config.seed)
  cfg.shard_index, cfg.shard_count = int(process_index), int(process_count)
  return cfg


# ------------------------------------------------------------------------------------------------------ DiT
def load_frozen_vae(vae_workdir: str):
  """(graphdef, params, rest) of the latest (EMA if kept) checkpoint of a `vae` run, for pure encode/decode."""
  from broncho_jax.train import restore   # local: restore imports the task registry, which imports this module
  if not vae_workdir:
    raise ValueError("config.model.vae_workdir is empty: the dit task needs a trained vae run directory")
  _, _, model = restore.load_run(vae_workdir, task="vae")
  return nnx.split(model, nnx.Param, ...)


def vae_latent_shape(vae_workdir: str) -> tuple[int, int, int]:
  from broncho_jax.train import restore
  return vae_lib.VAEConfig.from_dict(restore.read_config(vae_workdir, task="vae").model).latent_shape


@functools.lru_cache(maxsize=None)
def _vae_fns(vae_workdir: str):
  """Jitted encode/decode of a frozen VAE (cached: a run's train iterator and its evals share one)."""
  graphdef, params, rest = load_frozen_vae(vae_workdir)

  @jax.jit
  def encode(frames_u8):
    model = nnx.merge(graphdef, jax.lax.stop_gradient(params), rest)
    return model.encode(jnp.asarray(frames_u8, jnp.float32) / 255.0)

  @jax.jit
  def decode(z):
    return nnx.merge(graphdef, params, rest).decode(z)

  return encode, decode


@functools.lru_cache(maxsize=8)
def latent_windows(vae_workdir: str, path: str, split: str, context: int, horizon: int, val_fraction: float,
                   split_salt: str, mirrored: bool, encode_batch: int = 64):
  """Windows of frozen-VAE latents of one dataset split (cached per process)."""
  from data_pipeline import world_model_input as wmi
  frames = wmi.load_frames(path, split=split, context=context, horizon=horizon, val_fraction=val_fraction,
                           split_salt=split_salt)
  encode, _ = _vae_fns(vae_workdir)
  latents = wmi.encode_all(encode, frames.frames, encode_batch)
  flipped = wmi.encode_all(encode, np.ascontiguousarray(frames.frames[:, :, ::-1]), encode_batch) if mirrored else None
  return wmi.LatentWindows(latents=latents, latents_mirrored=flipped, frames=frames)


def dit_model_config(config, latent_shape) -> dit_lib.DiTConfig:
  """The DiTConfig of a `dit` experiment config: its model section, the latent shape, and the diffusion
  schedule (the warp prior converts its clean-latent output to noise with it, so the two cannot differ)."""
  m = dict(config.model.to_dict(), latent_shape=tuple(latent_shape))
  d = config.diffusion
  m.update(warp_num_timesteps=int(d.num_timesteps), warp_beta_start=float(d.beta_start),
           warp_beta_end=float(d.beta_end))
  return dit_lib.DiTConfig.from_dict(m)


def make_schedule(config) -> diffusion.Schedule:
  d = config.diffusion
  return diffusion.linear_schedule(int(d.num_timesteps), float(d.beta_start), float(d.beta_end))


class DiTTask:
  name = "dit"
  action_drop_prob = 0.0
  loss_space = "eps"
  schedule = None

  def build_model(self, config, rngs: nnx.Rngs) -> nnx.Module:
    self.schedule = make_schedule(config)
    self.action_drop_prob = float(config.model.get("action_drop_prob", 0.0))
    self.loss_space = str(config.model.get("loss_space", "eps"))
    if self.loss_space not in ("eps", "x0"):
      raise ValueError(f"config.model.loss_space must be 'eps' or 'x0', got {self.loss_space!r}")
    m = config.model.to_dict()
    if m.get("vae_workdir"):
      shape = vae_latent_shape(m["vae_workdir"])
      if m.get("latent_shape") and tuple(m["latent_shape"]) != tuple(shape):
        raise ValueError(f"config.model.latent_shape {m['latent_shape']} differs from the VAE's {shape}")
      m["latent_shape"] = shape
    elif not m.get("latent_shape"):
      raise ValueError("set config.model.vae_workdir (or latent_shape for a model without data)")
    return dit_lib.DiT(dit_model_config(config, m["latent_shape"]), rngs=rngs)

  def loss(self, model, batch, rng, train: bool):
    del train
    z, actions = batch["latents"], batch["actions"]
    n_context = z.shape[1] - actions.shape[1]
    k_noise, k_drop = jax.random.split(rng)
    # IRASim drops a sample's actions with probability p (NO_ACTION everywhere): an unconditional mode.
    drop = jax.random.uniform(k_drop, (z.shape[0], 1)) < self.action_drop_prob
    actions = jnp.where(drop, dit_lib.NO_ACTION, actions)
    x, t_frames, eps = diffusion.noised_window(self.schedule, z, n_context, k_noise)
    eps_pred = dit_lib.apply(model, x, t_frames, actions)
    if self.loss_space == "x0":
      return diffusion.x0_loss(self.schedule, x, t_frames, eps_pred, z, n_context), {}
    return diffusion.epsilon_loss(eps_pred, eps, n_context), {}

  def eval_outputs(self, model, batch) -> dict:
    """Per-window epsilon loss at the batch's fixed noise and timesteps, with true and with swapped actions."""
    z, noise, t = batch["latents"], batch["noise"], batch["t"]
    n_context = z.shape[1] - batch["actions"].shape[1]
    sched = self.schedule
    future = (jnp.arange(z.shape[1]) >= n_context)
    t_frames = jnp.where(future[None], t[:, None], 0).astype(jnp.int32)
    mask = future.reshape((1, -1) + (1,) * (z.ndim - 2))
    x = jnp.where(mask, diffusion.q_sample(sched, z, t_frames, noise), z)
    out = {}
    for key, actions in (("loss", batch["actions"]), ("loss_shuffled", batch["actions_shuffled"])):
      eps_pred = dit_lib.apply(model, x, t_frames, actions)
      out[key] = diffusion.epsilon_loss(eps_pred, noise, n_context, per_example=True)
    return out

  def _sources(self, config, split: str, mixture=None) -> list:
    inp = config.input
    entries = [dict(e) for e in (mixture if mixture is not None else inp.mixture) if float(e.get("weight", 1)) > 0]
    if not entries:
      raise ValueError("the world-model mixture has no component with a positive weight")
    return [latent_windows(config.model.vae_workdir, e["path"], split, int(inp.context), int(inp.horizon),
                           float(inp.val_fraction), str(inp.split_salt),
                           split == "train" and float(inp.mirror_p) > 0, int(inp.get("encode_batch", 64)))
            for e in entries], [float(e.get("weight", 1.0)) for e in entries]

  def train_iterator(self, config, local_batch: int, process_index: int, process_count: int):
    from data_pipeline import world_model_input as wmi
    sources, weights = self._sources(config, "train")
    return iter(wmi.train_dataset(sources, weights, batch_size=local_batch, seed=int(config.seed),
                                  mirror_p=float(config.input.mirror_p), shard_index=process_index,
                                  shard_count=process_count, read_threads=int(config.input.get("read_threads", 1))))

  def evaluate(self, config, eval_fn) -> dict:
    """eval/<name>/{eps_loss, eps_loss_shuffled_actions, action_gap, eps_loss_t<bucket>, n}."""
    from data_pipeline import world_model_input as wmi
    out = {}
    T = int(config.diffusion.num_timesteps)
    for name, ev in config.get("evals", {}).items():
      try:
        sources, _ = self._sources(config, ev.get("split", "val"), ev.get("mixture", None))
      except ValueError as e:
        logging.warning("skipping eval %s: %s", name, e)
        continue
      # Shuffled once (seeded): windows of a batch then come from all over the split, so the actions they
      # swap are unrelated, not the neighbouring window's (which overlap the true ones by K-1 steps).
      batches = wmi.eval_dataset(sources, batch_size=int(ev.get("batch_size", config.input.batch_size)),
                                 shard_index=jax.process_index(), shard_count=jax.process_count(),
                                 shuffle_seed=int(config.seed))
      rows = {"loss": [], "loss_shuffled": [], "t": [], "valid": []}
      for i, batch in enumerate(batches):
        if ev.get("max_batches") and i >= int(ev.max_batches):
          break
        valid = batch["valid"]
        rng = np.random.default_rng([int(config.seed), i])   # the same noise and t at every evaluation
        b = len(valid)
        t = rng.integers(0, T, b).astype(np.int32)
        noise = rng.standard_normal(batch["latents"].shape).astype(np.float32)
        order = np.arange(b)
        idx = rng.permutation(np.flatnonzero(valid))
        order[idx] = np.roll(idx, 1)   # a random cycle: each real window gets another real window's actions
        res = eval_fn({"latents": batch["latents"], "actions": batch["actions"], "noise": noise, "t": t,
                       "actions_shuffled": batch["actions"][order]})
        for k in ("loss", "loss_shuffled"):
          rows[k].append(np.asarray(res[k]))
        rows["t"].append(t)
        rows["valid"].append(valid)
      if not rows["t"]:
        continue
      # Every process's share (padded to equal lengths, `valid` marks real windows): scores of the whole split.
      loss, shuf, t_all, valid = distributed.gather_hosts(
          tuple(np.concatenate(rows[k]) for k in ("loss", "loss_shuffled", "t", "valid")))
      loss, shuf, t_all = loss[valid], shuf[valid], t_all[valid]
      res = {"eps_loss": float(loss.mean()), "eps_loss_shuffled_actions": float(shuf.mean()),
             "action_gap": float(shuf.mean() - loss.mean()), "n": int(len(loss))}
      for lo, hi in ((0, T // 4), (T // 4, T // 2), (T // 2, T)):
        sel = (t_all >= lo) & (t_all < hi)
        if sel.any():
          res[f"eps_loss_t{lo}_{hi}"] = float(loss[sel].mean())
          res[f"eps_loss_shuffled_t{lo}_{hi}"] = float(shuf[sel].mean())
      out.update({f"eval/{name}/{k}": v for k, v in res.items()})
    return out

