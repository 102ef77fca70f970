"""Reading run directories: the one module that opens a run's `config.json` and restores its checkpoints.

A run directory is what `broncho train` writes (train/loop.py): `config.json`, `metrics.jsonl`, and orbax
checkpoints under `checkpoints/`. Everything that needs a trained model -- evaluation, export, the critic,
style transfer, the world model's frozen VAE -- comes through here, so the rebuilding rule lives once: the
train state is rebuilt exactly as the trainer built it (same task, same optimizer layout), then restored whole.
"""
from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from broncho_jax.train import checkpoint as ckpt_lib, optim, state as state_lib, tasks

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"


def is_run_dir(workdir: str) -> bool:
  return bool(workdir) and os.path.isfile(os.path.join(workdir, CONFIG_FILE))


def read_config(workdir: str, task: str | None = None) -> ml_collections.ConfigDict:
  """The run's config (as the trainer wrote it); `task` checks that the run trained that task."""
  path = os.path.join(workdir, CONFIG_FILE)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{workdir}: no {CONFIG_FILE} (not a run directory)")
  try:
    with open(path) as f:
      config = ml_collections.ConfigDict(json.load(f))
  except json.JSONDecodeError as e:
    raise ValueError(f"{path}: not valid JSON ({e})") from None
  if task is not None and config.get("task") != task:
    raise ValueError(f"{workdir} is a {config.get('task')!r} run, not a {task} run ({path}: field 'task')")
  return config


def restore(workdir: str, *, task: str | None = None, step: int | None = None, model_overrides: dict | None = None):
  """(config, task object, graphdef, restored train state) of a run's checkpoint (the latest by default).
  `model_overrides` replace fields of the run's `config.model` before the model is built, e.g. the new place
  of a moved VAE run whose config a DiT reads for its latent shape."""
  config = read_config(workdir, task)
  if model_overrides:
    config.model.update(model_overrides)
  task_obj = tasks.get_task(config.task)
  config.opt.total_steps = int(config.train.steps)
  ema = float(config.opt.get("ema_decay", 0.0)) > 0
  graphdef, state = state_lib.init_state(task_obj, config, optim.make_optimizer(config.opt), seed=int(config.seed),
                                         ema=ema)
  ckpt = ckpt_lib.Checkpointer(os.path.join(workdir, CHECKPOINT_DIR), async_save=False)
  try:
    restored = ckpt.restore(ckpt_lib.abstract_like(state), step=step)
  finally:
    ckpt.close()
  return config, task_obj, graphdef, restored


def load_run(workdir: str, use_ema: bool = True, *, task: str | None = None, step: int | None = None,
             with_step: bool = False, model_overrides: dict | None = None):
  """(config, task object, model) of a run's checkpoint, the model in eval mode (EMA weights when kept);
  `with_step` appends the checkpoint's step."""
  config, task_obj, graphdef, restored = restore(workdir, task=task, step=step, model_overrides=model_overrides)
  params = restored.ema if (use_ema and getattr(restored, "ema", None) is not None) else restored.params
  model = nnx.merge(graphdef, params, restored.model_state)
  model.eval()
  return (config, task_obj, model, int(np.asarray(restored.step))) if with_step else (config, task_obj, model)


def latest_step(workdir: str) -> int | None:
  """The newest checkpoint step of a run directory (None before its first checkpoint), without restoring it."""
  ckpt = os.path.join(workdir, CHECKPOINT_DIR)
  steps = [int(d) for d in os.listdir(ckpt) if d.isdigit()] if os.path.isdir(ckpt) else []
  return max(steps) if steps else None


def history_frames(workdir: str) -> int:
  """The observation history P of a policy run (frames before the current one)."""
  return int(read_config(workdir).model.get("context_size", 1))


def init_from(state: state_lib.TrainState, source: str, n_replicas: int = 1) -> state_lib.TrainState:
  """`state` with the parameters and model state (BatchNorm statistics; EMA reset to them) of the latest
  checkpoint of run directory `source`: fine-tuning with a fresh optimizer, schedule and step count.

  The source must have built the same network (same parameter tree and shapes): a mismatch is an error that
  names the first differing entry, never a silent partial load. With replicas every one starts from it.
  """
  if not is_run_dir(source):
    raise FileNotFoundError(f"init_from {source!r}: not a run directory (no {CONFIG_FILE}); "
                            "a run written by `broncho train` is expected")
  _, _, _, restored = restore(source)
  mine = state.params if n_replicas == 1 else jax.tree.map(lambda x: x[0], state.params)
  for what, ref, got in (("params", mine, restored.params),
                         ("model_state", state.model_state if n_replicas == 1
                          else jax.tree.map(lambda x: x[0], state.model_state), restored.model_state)):
    ref_paths = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_leaves_with_path(ref)}
    got_paths = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_leaves_with_path(got)}
    for key in sorted(set(ref_paths) | set(got_paths)):
      a, b = ref_paths.get(key), got_paths.get(key)
      if a is None or b is None or np.shape(a) != np.shape(b):
        raise ValueError(f"init_from {source}: {what}{key} is {None if b is None else np.shape(b)} there and "
                         f"{None if a is None else np.shape(a)} in this run's model (a different network)")
  params, model_state = restored.params, restored.model_state
  if n_replicas > 1:
    params, model_state = (jax.tree.map(lambda x: jnp.stack([x] * n_replicas), t) for t in (params, model_state))
  return state.replace(params=params, model_state=model_state,
                       ema=None if state.ema is None else jax.tree.map(jnp.copy, params))
