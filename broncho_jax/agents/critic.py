"""The world-model critic: which candidate action sequence brings the scope's view closest to the target view.

The paper (World model Implementation): when the strategic agent's plan conflicts with the reactive agent, each
candidate action sequence is rolled out by the action-conditioned latent DiT from the current frames, and the
candidate whose predicted final frame is perceptually closest (LPIPS) to the target's virtual view wins.

`rank_candidates` is that decision as ONE jitted pure function, frames in, scores out:
  encode the context frames (VAE posterior mean) -> `diffusion.sample_candidates` (few-step DDIM, one noise key
  shared by every candidate, so the ranking reflects the actions and not the draws) -> decode only the LAST
  predicted frame of each candidate (the only frame scored: decoding all K would double the VAE's share of the
  cost) -> LPIPS to the target view -> argmin (lower = closer; consensus.py executes `candidates[best, 0]`).

Why this module imports no flax at module level: `broncho_jax.agents` is imported by the flax-free runtime.
Flax, the models and the diffusion code are imported inside the functions that trace or restore; the runtime
never calls those -- it runs the exported `critic_decision` of a bundle (`export_critic`, `use_world_model`).
`agents/__init__.py` does not import this module (tests/agents/test_import_hygiene.py).

The noise: a fixed key per critic (`critic_key(seed)`), the same at every decision, so a decision is a pure
function of (frames, candidates, target) and the exported critic reproduces the training-side one exactly.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.actions import NUM_ACTIONS
from broncho_jax.models import lpips as lpips_lib   # plain jax + numpy: safe for the runtime import path

logger = logging.getLogger(__name__)

CRITIC_FUNCTION = "critic_decision"
CRITIC_ARGS = ("history_frames", "candidates", "target_view")
CRITIC_OUTPUTS = ("scores", "best")
NOISE_KEY = "noise_key"          # the critic's fixed key travels with its weights (raw uint32 key data)
SCHEDULE_FIELDS = ("betas", "alphas", "alphas_cumprod", "alphas_cumprod_prev", "posterior_variance")
# The experiments' horizons (experiments/world_model.py): the DiT window is 1 context + K future frames.
VARIANT_HORIZON = {"paper": 15, "small": 5, "tiny": 2}


@functools.partial(jax.tree_util.register_dataclass, data_fields=["vae", "dit", "lpips", "schedule"],
                   meta_fields=["vae_graphdef", "dit_graphdef", "context_frames", "max_steps", "image_shape"])
@dataclasses.dataclass(frozen=True)
class CriticParams:
  """Everything a decision needs. Arrays are leaves; the graph definitions and sizes are static."""
  vae_graphdef: Any                  # nnx.GraphDef of the frozen VAE
  dit_graphdef: Any                  # nnx.GraphDef of the DiT
  context_frames: int                # h+1 frames the DiT conditions on
  max_steps: int                     # K the DiT was trained to roll out (max_frames - context_frames)
  image_shape: tuple[int, int, int]  # (H, W, 3) of frames and target views
  vae: Any                           # nnx.State: encoder, decoder, running latent statistics
  dit: Any                           # nnx.State
  lpips: lpips_lib.LPIPSParams
  schedule: dict[str, jax.Array]     # diffusion.Schedule's arrays, by field name


def critic_key(seed: int = 0) -> jax.Array:
  """The critic's noise key: the seed folded with a stable name (DESIGN.md's rule for every draw)."""
  return jax.random.fold_in(jax.random.key(int(seed)), zlib.crc32(b"critic") & 0x7FFFFFFF)


def context_window(history_frames: jax.Array, n: int) -> jax.Array:
  """The last `n` frames, oldest first; a shorter history is padded in front with its oldest frame (as the
  runtime pads at episode start). A gather, not a slice, so a symbolic history length exports."""
  idx = jnp.maximum(jnp.arange(n) + (history_frames.shape[0] - n), 0)
  return jnp.take(history_frames, idx, axis=0)


def _unit(frames_u8: jax.Array, what: str, shape: tuple[int, ...]) -> jax.Array:
  if frames_u8.dtype != jnp.uint8 or tuple(frames_u8.shape[-3:]) != tuple(shape):
    raise ValueError(f"{what} must be uint8 (..., {', '.join(map(str, shape))}), got {frames_u8.dtype}"
                     f"{tuple(frames_u8.shape)}")
  return frames_u8.astype(jnp.float32) / 255.0


@functools.partial(jax.jit, static_argnames=("ddim_steps", "clip_x0"))
def rank_candidates(params: CriticParams, history_frames: jax.Array, candidates: jax.Array, target_view: jax.Array,
                    key: jax.Array, *, ddim_steps: int = 4, clip_x0: float | None = None
                    ) -> tuple[jax.Array, jax.Array]:
  """(LPIPS scores (K,) float32, best index () int32) of K candidate action sequences (K, S) int32.

  history_frames (n, H, W, 3) uint8, oldest first (the last `context_frames` are used); target_view (H, W, 3)
  uint8; S <= params.max_steps. Lower score = predicted final frame closer to the target.
  """
  from flax import nnx  # lazy: see the module docstring
  from broncho_jax import diffusion
  from broncho_jax.models import dit as dit_lib
  if history_frames.ndim != 4:
    raise ValueError(f"history_frames must be (n, H, W, 3), got shape {history_frames.shape}")
  if candidates.ndim != 2 or not 1 <= candidates.shape[1] <= params.max_steps:
    raise ValueError(f"candidates must be (K, S) with 1 <= S <= {params.max_steps} (the DiT's trained horizon), "
                     f"got shape {candidates.shape}")
  context = _unit(context_window(history_frames, params.context_frames), "history_frames", params.image_shape)
  target = _unit(target_view, "target_view", params.image_shape)
  vae = nnx.merge(params.vae_graphdef, params.vae)
  z_context = vae.encode(context)                                          # (h+1, h', w', c)
  model_fn = dit_lib.make_model_fn(params.dit_graphdef, params.dit)
  windows = diffusion.sample_candidates(model_fn, z_context, candidates.astype(jnp.int32), key,
                                        diffusion.Schedule(**params.schedule), sampler="ddim",
                                        steps=ddim_steps, clip_x0=clip_x0)  # (K, h+1+S, h', w', c)
  final_KxHxWx3 = vae.decode(windows[:, -1])
  scores = lpips_lib.lpips_distance(params.lpips, final_KxHxWx3, jnp.broadcast_to(target, final_KxHxWx3.shape))
  return scores, jnp.argmin(scores).astype(jnp.int32)


# ------------------------------------------------------------------------------------------ the callable
class Critic:
  """The consensus' critic: `critic(history_frames, candidates, target_view) -> (scores (K,), best)`."""

  def __init__(self, params: CriticParams, *, ddim_steps: int = 4, seed: int = 0, clip_x0: float | None = None,
               source: dict | None = None):
    if ddim_steps < 1:
      raise ValueError(f"ddim_steps must be >= 1, got {ddim_steps}")
    self.params, self.ddim_steps, self.seed, self.clip_x0 = params, int(ddim_steps), int(seed), clip_x0
    self.key = critic_key(seed)
    self.source = dict(source or {})

  @property
  def context_frames(self) -> int:
    return self.params.context_frames

  @property
  def steps(self) -> int:
    return self.params.max_steps

  def check(self, history_frames, candidates, target_view) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Host-side validation with errors that name the argument (the jitted function sees shapes only)."""
    shape = tuple(self.params.image_shape)
    hist = np.asarray(history_frames)
    if hist.ndim == 3:
      hist = hist[None]
    if hist.dtype != np.uint8 or hist.ndim != 4 or hist.shape[1:] != shape or len(hist) == 0:
      raise ValueError(f"history_frames must be uint8 (n >= 1, {', '.join(map(str, shape))}), got "
                       f"{hist.dtype}{hist.shape}")
    target = np.asarray(target_view)
    if target.dtype != np.uint8 or target.shape != shape:
      raise ValueError(f"target_view must be uint8 {shape}, got {target.dtype}{target.shape}")
    cands = np.asarray(candidates)
    if cands.ndim != 2 or cands.shape[0] < 1 or not 1 <= cands.shape[1] <= self.steps:
      raise ValueError(f"candidates must be (K >= 1, S <= {self.steps}) action ids, got shape {cands.shape}")
    if not np.issubdtype(cands.dtype, np.integer) or cands.min() < 0 or cands.max() >= NUM_ACTIONS:
      raise ValueError(f"candidates must be integer actions in 0..{NUM_ACTIONS - 1}, got {cands.tolist()}")
    return hist, cands.astype(np.int32), target

  def __call__(self, history_frames, candidates, target_view) -> tuple[np.ndarray, int]:
    hist, cands, target = self.check(history_frames, candidates, target_view)
    scores, best = rank_candidates(self.params, hist, cands, target, self.key, ddim_steps=self.ddim_steps,
                                   clip_x0=self.clip_x0)
    return np.asarray(scores), int(best)


# ------------------------------------------------------------------------------------------ building params
def schedule_arrays(schedule) -> dict[str, jax.Array]:
  return {f: getattr(schedule, f) for f in SCHEDULE_FIELDS}


def params_from_models(vae_model, dit_model, schedule, *, context_frames: int = 1,
                       lpips: lpips_lib.LPIPSParams | None = None, net: str = "alex") -> CriticParams:
  """CriticParams of an in-memory VAE and DiT (NNX modules) and their diffusion.Schedule."""
  from flax import nnx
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
  from broncho_jax import configs
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  if variant not in VARIANT_HORIZON:
    raise ValueError(f"unknown variant {variant!r}; use one of {sorted(VARIANT_HORIZON)}")
  return (configs.load_config(os.path.join(root, "experiments", f"vae.py:{variant}")),
          configs.load_config(os.path.join(root, "experiments", f"world_model.py:{variant}")))


def params_from_configs(vae_config, wm_config, *, seed: int = 0, net: str = "alex", abstract: bool = False,
                        lpips: lpips_lib.LPIPSParams | None = None) -> CriticParams:
  """Freshly initialised CriticParams of a `vae` and a `dit` experiment config (tests, benchmarks).

  `abstract`: shapes only (jax.ShapeDtypeStruct leaves), for lowering and cost analysis without the memory.
  """
  from flax import nnx
  from broncho_jax.models import dit as dit_lib, vae as vae_lib
  from broncho_jax.train.tasks.world_model import make_schedule
  vcfg = vae_lib.VAEConfig.from_dict(vae_config.model)
  m = wm_config.model.to_dict()
  m["latent_shape"] = vcfg.latent_shape
  dcfg = dit_lib.DiTConfig.from_dict(m)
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


def _run_model_config(workdir: str) -> dict:
  path = os.path.join(workdir, "config.json")
  if not os.path.exists(path):
    raise FileNotFoundError(f"{workdir}: no config.json (not a run directory)")
  with open(path) as f:
    return json.load(f)


def load_params(vae_workdir: str | None, dit_workdir: str, *, net: str = "alex") -> tuple[CriticParams, dict]:
  """(CriticParams, source info) of trained runs; `vae_workdir` None takes the DiT run's own VAE."""
  from broncho_jax.eval import policies   # restores with flax/orbax: training environment only
  dit_cfg = _run_model_config(dit_workdir)
  if dit_cfg.get("task") != "dit":
    raise ValueError(f"{dit_workdir} is a {dit_cfg.get('task')!r} run, not a dit run")
  trained_vae = dit_cfg["model"].get("vae_workdir") or None
  vae_workdir = vae_workdir or trained_vae
  if not vae_workdir:
    raise ValueError(f"{dit_workdir}: its config names no vae_workdir; pass vae_workdir")
  if trained_vae and os.path.realpath(trained_vae) != os.path.realpath(vae_workdir):
    logger.warning("the DiT in %s was trained on latents of %s, not %s: its predictions may be meaningless",
                   dit_workdir, trained_vae, vae_workdir)
  vae_config, _, vae_model = policies.load_run(vae_workdir)
  if vae_config.task != "vae":
    raise ValueError(f"{vae_workdir} is a {vae_config.task!r} run, not a vae run")
  config, task, dit_model = policies.load_run(dit_workdir)
  params = params_from_models(vae_model, dit_model, task.schedule, context_frames=int(config.input.context) + 1,
                              net=net)
  source = {"weights": "trained", "vae_workdir": os.path.abspath(vae_workdir),
            "dit_workdir": os.path.abspath(dit_workdir), "lpips_net": params.lpips.net}
  return params, source


def load_critic(vae_workdir: str | None, dit_workdir: str, *, ddim_steps: int = 4, net: str = "alex",
                seed: int = 0, clip_x0: float | None = None) -> Critic:
  """The critic of a trained `vae` run and `dit` run (restored with flax/orbax, imported only here)."""
  params, source = load_params(vae_workdir, dit_workdir, net=net)
  return Critic(params, ddim_steps=ddim_steps, seed=seed, clip_x0=clip_x0, source=source)


# ------------------------------------------------------------------------------------------ export
def critic_function(params: CriticParams, *, ddim_steps: int, seed: int = 0, clip_x0: float | None = None):
  """(pure `decision(weights, history_frames, candidates, target_view) -> (scores, best)`, flat weights)."""
  from broncho_jax.runtime.bundle import path_name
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


def use_world_model(vae_workdir: str | None, dit_workdir: str, *, ddim_steps: int = 4, seed: int = 0,
                    net: str = "alex", critic: Critic | None = None) -> None:
  """Registers the critic exporter, so `export.export_bundle(..., include_critic=True)` adds this world model
  (or an in-memory `critic`); the runs are restored when the bundle is exported."""
  from broncho_jax import export

  def exporter(writer, workdir):
    del workdir   # the reactive run: the world model is a separate pair of runs
    c = critic or load_critic(vae_workdir, dit_workdir, ddim_steps=ddim_steps, net=net, seed=seed)
    return export_to_writer(writer, c)

  export.register_critic_exporter(exporter)


_WRITER_FIELDS = ("format", "format_version", "created", "jax_version", "jaxlib_version", "functions", "files",
                  "manifest_sha256")


def export_critic(vae_workdir: str | None, dit_workdir: str, bundle_dir: str, *, ddim_steps: int = 4, seed: int = 0,
                  net: str = "alex", critic: Critic | None = None, overwrite: bool = False) -> dict:
  """Adds the critic to an existing (verified) bundle and rewrites its manifest; returns the new manifest."""
  from broncho_jax import export
  from broncho_jax.runtime import bundle as bundle_lib
  manifest = bundle_lib.read_manifest(bundle_dir)
  bundle_lib.verify_files(bundle_dir, manifest)
  if manifest["jax_version"] != jax.__version__:
    raise ValueError(f"{bundle_dir}: exported with jax {manifest['jax_version']}, this is jax {jax.__version__}: "
                     f"re-export the whole bundle rather than mix versions in one manifest")
  if CRITIC_FUNCTION in manifest["functions"] and not overwrite:
    raise FileExistsError(f"{bundle_dir}: already has a critic (pass overwrite=True to replace it)")
  critic = critic or load_critic(vae_workdir, dit_workdir, ddim_steps=ddim_steps, net=net, seed=seed)
  platforms = tuple(manifest["functions"][manifest["policy"]]["platforms"])
  writer = export.BundleWriter(bundle_dir, platforms, overwrite=True)   # removes the manifest first
  writer.functions = {k: v for k, v in manifest["functions"].items() if k != CRITIC_FUNCTION}
  writer.files = [f for f in manifest["files"] if not f.startswith(CRITIC_FUNCTION + ".")]
  entry = export_to_writer(writer, critic)
  return writer.finish({**{k: v for k, v in manifest.items() if k not in _WRITER_FIELDS}, "critic": entry})
