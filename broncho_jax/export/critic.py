"""Building the world-model critic (from in-memory models, experiment configs or trained runs) and writing it
into a runtime bundle. The decision itself (`rank_candidates`, `Critic`) is broncho_jax/agents/critic.py.

In a bundle the critic is one more `jax.export` function, `critic_decision(weights, history_frames,
candidates, target_view) -> (scores, best)`, with its weights (VAE, DiT, LPIPS, the diffusion schedule and
the fixed noise key) in its own `.npz`, so the runtime ranks candidates without flax.
"""
from __future__ import annotations

import json
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax import configs
from broncho_jax.agents.critic import (CRITIC_ARGS, CRITIC_FUNCTION, CRITIC_OUTPUTS, NOISE_KEY, SCHEDULE_FIELDS,
                                       VARIANT_HORIZON, Critic, CriticParams, critic_key, rank_candidates)
from broncho_jax.export.bundle_writer import BundleWriter
from broncho_jax.metrics import lpips as lpips_lib
from broncho_jax.models import dit as dit_lib, vae as vae_lib
from broncho_jax.formats import bundle as bundle_lib
from broncho_jax.formats.bundle import path_name
from broncho_jax.train import restore
from broncho_jax.train.tasks.world_model import dit_model_config, make_schedule

logger = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------ building params
def schedule_arrays(schedule) -> dict[str, jax.Array]:
  return {f: getattr(schedule, f) for f in SCHEDULE_FIELDS}


def params_from_models(vae_model, dit_model, schedule, *, context_frames: int = 1,
                       lpips: lpips_lib.LPIPSParams | None = None, net: str = "alex") -> CriticParams:
  """CriticParams of an in-memory VAE and DiT (NNX modules) and their diffusion.Schedule."""
  dcfg, vcfg = dit_model.config, vae_model.config
  if tuple(dcfg.latent_shape) != tuple(vcfg.latent_shape):
    raise ValueError(f"DiT latent_shape {dcfg.latent_shape} differs from the VAE's {vcfg.latent_shape}")
  if not 1 <= context_frames < dcfg.max_frames:
    raise ValueError(f"context_frames must be in [1, {dcfg.max_frames}), got {context_frames}")
  vae_graphdef, vae_state = nnx.split(vae_model)
  dit_graphdef, dit_state = nnx.split(dit_model)
  return CriticParams(vae_graphdef=vae_graphdef, dit_graphdef=dit_graphdef, context_frames=int(context_frames),
                      max_steps=int(dcfg.max_frames - context_frames),
                      image_shape=(int(vcfg.image_height), int(vcfg.image_width), 3), vae=vae_state, dit=dit_state,
                      lpips=lpips if lpips is not None else lpips_lib.load_lpips(net),
                      schedule=schedule_arrays(schedule))


def experiment_configs(variant: str):
  """(vae config, world-model config) ConfigDicts of experiments/{vae,world_model}.py for `variant`."""
  if variant not in VARIANT_HORIZON:
    raise ValueError(f"unknown variant {variant!r}; use one of {sorted(VARIANT_HORIZON)}")
  return (configs.load_config(configs.experiment_spec("vae.py", variant)),
          configs.load_config(configs.experiment_spec("world_model.py", variant)))


def params_from_configs(vae_config, wm_config, *, seed: int = 0, net: str = "alex", abstract: bool = False,
                        lpips: lpips_lib.LPIPSParams | None = None) -> CriticParams:
  """Freshly initialised CriticParams of a `vae` and a `dit` experiment config (tests, benchmarks).

  `abstract`: shapes only (jax.ShapeDtypeStruct leaves), for lowering and cost analysis without the memory.
  """
  vcfg = vae_lib.VAEConfig.from_dict(vae_config.model)
  dcfg = dit_model_config(wm_config, vcfg.latent_shape)
  build = lambda: (vae_lib.VAE(vcfg, rngs=nnx.Rngs(seed)), dit_lib.DiT(dcfg, rngs=nnx.Rngs(seed + 1)))  # noqa: E731
  vae_model, dit_model = nnx.eval_shape(build) if abstract else build()
  if lpips is None:
    lpips = lpips_lib.load_lpips(net)
    if abstract:
      lpips = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), lpips)
  params = params_from_models(vae_model, dit_model, make_schedule(wm_config),
                              context_frames=int(wm_config.input.context) + 1, lpips=lpips)
  if abstract:
    params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
  return params


def random_critic(config: str | tuple = "small", *, ddim_steps: int = 4, seed: int = 0, net: str = "alex") -> Critic:
  """A critic of freshly initialised models: a variant name ("paper", "small", "tiny") or a pair of experiment
  ConfigDicts (vae, world model). The DiT's adaLN-Zero init predicts zero noise, so its scores do not depend
  on the actions: fine for latency, useless as a critic."""
  vae_config, wm_config = experiment_configs(config) if isinstance(config, str) else config
  params = params_from_configs(vae_config, wm_config, seed=seed, net=net)
  return Critic(params, ddim_steps=ddim_steps, seed=seed, source={"weights": "random init",
                                                                  "variant": config if isinstance(config, str)
                                                                  else None})


def same_vae_weights(trained_vae: str, vae_model) -> bool | None:
  """Whether the run `trained_vae` (the VAE a DiT was trained on) holds `vae_model`'s weights and running
  latent statistics (they scale every latent), leaf by leaf; None when it cannot be read. Weights, not paths: a copied or moved run holds the same VAE, and warning
  about it would teach users to ignore the warning."""
  try:
    _, _, theirs = restore.load_run(trained_vae, task="vae")
  except (FileNotFoundError, ValueError, OSError):
    return None
  a, b = (jax.tree.leaves(nnx.state(m)) for m in (theirs, vae_model))
  return len(a) == len(b) and all(x.shape == y.shape and np.array_equal(np.asarray(x), np.asarray(y))
                                  for x, y in zip(a, b))


def load_params(vae_workdir: str | None, dit_workdir: str, *, net: str = "alex") -> tuple[CriticParams, dict]:
  """(CriticParams, source info) of trained runs; `vae_workdir` None takes the DiT run's own VAE."""
  dit_cfg = restore.read_config(dit_workdir, task="dit")
  trained_vae = dit_cfg.model.get("vae_workdir") or None
  vae_workdir = vae_workdir or trained_vae
  if not vae_workdir:
    raise ValueError(f"{dit_workdir}: its config names no vae_workdir; pass vae_workdir")
  _, _, vae_model = restore.load_run(vae_workdir, task="vae")
  same = True
  if trained_vae and os.path.realpath(trained_vae) != os.path.realpath(vae_workdir):
    same = same_vae_weights(trained_vae, vae_model)
    if same is None:
      logger.warning("the DiT in %s was trained on latents of %s, which has no readable run any more: nothing "
                     "shows that %s holds the same VAE", dit_workdir, trained_vae, vae_workdir)
    elif not same:
      logger.warning("the DiT in %s was trained on latents of %s, whose weights differ from %s's: its "
                     "predictions may be meaningless", dit_workdir, trained_vae, vae_workdir)
  # A DiT reads its VAE's config for the latent shape when it is built: from the given VAE, if its own is gone.
  config, task, dit_model = restore.load_run(dit_workdir, task="dit",
                                             model_overrides=None if same else {"vae_workdir": vae_workdir})
  params = params_from_models(vae_model, dit_model, task.schedule, context_frames=int(config.input.context) + 1,
                              net=net)
  source = {"weights": "trained", "vae_workdir": os.path.abspath(vae_workdir),
            "dit_workdir": os.path.abspath(dit_workdir), "lpips_net": params.lpips.net}
  return params, source


def load_critic(vae_workdir: str | None, dit_workdir: str, *, ddim_steps: int = 4, net: str = "alex",
                seed: int = 0, clip_x0: float | None = None) -> Critic:
  """The critic of a trained `vae` run and `dit` run."""
  params, source = load_params(vae_workdir, dit_workdir, net=net)
  return Critic(params, ddim_steps=ddim_steps, seed=seed, clip_x0=clip_x0, source=source)


# ------------------------------------------------------------------------------------------ export
def critic_function(params: CriticParams, *, ddim_steps: int, seed: int = 0, clip_x0: float | None = None):
  """(pure `decision(weights, history_frames, candidates, target_view) -> (scores, best)`, flat weights)."""
  leaves, treedef = jax.tree_util.tree_flatten_with_path(params)
  names = [path_name(p) for p, _ in leaves]
  if len(set(names)) != len(names) or NOISE_KEY in names:
    raise ValueError("critic weight names collide after flattening")
  weights = {n: np.asarray(v) for n, (_, v) in zip(names, leaves)}
  weights[NOISE_KEY] = np.asarray(jax.random.key_data(critic_key(seed)))

  def decision(w, history_frames, candidates, target_view):
    p = jax.tree_util.tree_unflatten(treedef, [w[n] for n in names])
    key = jax.random.wrap_key_data(w[NOISE_KEY])
    return rank_candidates(p, history_frames, candidates, target_view, key, ddim_steps=ddim_steps,
                           clip_x0=clip_x0)

  return decision, weights


def export_to_writer(writer, critic: Critic) -> dict:
  """Writes `critic_decision` through `BundleWriter.export_function`; returns the manifest's `critic` entry.

  History length n and candidate count K are symbolic (one artifact serves the consensus' 2 candidates, the
  benchmark's 6 and any history the runtime keeps); the steps per candidate S are fixed at the DiT's horizon.
  """
  p = critic.params
  fn, weights = critic_function(p, ddim_steps=critic.ddim_steps, seed=critic.seed, clip_x0=critic.clip_x0)
  n, k = jax.export.symbolic_shape("n, k")
  args = (jax.ShapeDtypeStruct((n,) + tuple(p.image_shape), jnp.uint8),
          jax.ShapeDtypeStruct((k, p.max_steps), jnp.int32),
          jax.ShapeDtypeStruct(tuple(p.image_shape), jnp.uint8))
  writer.export_function(CRITIC_FUNCTION, fn, args, weights, arg_names=CRITIC_ARGS, out_names=CRITIC_OUTPUTS)
  return {"function": CRITIC_FUNCTION, "score": "lpips", "lower_is_better": True, "lpips_net": p.lpips.net,
          "ddim_steps": critic.ddim_steps, "steps": p.max_steps, "context_frames": p.context_frames,
          "noise_seed": critic.seed, "clip_x0": critic.clip_x0,
          "source": json.loads(json.dumps(critic.source, default=str))}


_WRITER_FIELDS = ("format", "format_version", "created", "jax_version", "jaxlib_version", "functions", "files",
                  "manifest_sha256")


def export_critic(vae_workdir: str | None, dit_workdir: str, bundle_dir: str, *, ddim_steps: int = 4, seed: int = 0,
                  net: str = "alex", critic: Critic | None = None, overwrite: bool = False) -> dict:
  """Adds the critic to an existing (verified) bundle and rewrites its manifest; returns the new manifest."""
  manifest = bundle_lib.read_manifest(bundle_dir)
  bundle_lib.verify_files(bundle_dir, manifest)
  if manifest["jax_version"] != jax.__version__:
    raise ValueError(f"{bundle_dir}: exported with jax {manifest['jax_version']}, this is jax {jax.__version__}: "
                     f"re-export the whole bundle rather than mix versions in one manifest")
  if CRITIC_FUNCTION in manifest["functions"] and not overwrite:
    raise FileExistsError(f"{bundle_dir}: already has a critic (pass overwrite=True to replace it)")
  critic = critic or load_critic(vae_workdir, dit_workdir, ddim_steps=ddim_steps, net=net, seed=seed)
  platforms = tuple(manifest["functions"][manifest["policy"]]["platforms"])
  writer = BundleWriter(bundle_dir, platforms, overwrite=True)   # removes the manifest first
  writer.functions = {k: v for k, v in manifest["functions"].items() if k != CRITIC_FUNCTION}
  writer.files = [f for f in manifest["files"] if not f.startswith(CRITIC_FUNCTION + ".")]
  entry = export_to_writer(writer, critic)
  return writer.finish({**{k: v for k, v in manifest.items() if k not in _WRITER_FIELDS}, "critic": entry})
