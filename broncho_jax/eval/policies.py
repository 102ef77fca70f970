"""Policies for closed-loop trials: a trained run directory, or a fixed rule (random, constant).

`trained_policy(workdir)` rebuilds the model from the run's `config.json`, restores the latest checkpoint's
parameters and returns a jitted batched `policy(obs, goal, active) -> actions` (argmax of the logits).
The runtime has its own exported-bundle path; this one is for evaluation inside the training environment.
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


def load_run(workdir: str, use_ema: bool = True):
  """(config, task, model) of the latest checkpoint in a run directory, model in eval mode."""
  path = os.path.join(workdir, "config.json")
  if not os.path.exists(path):
    raise FileNotFoundError(f"{workdir}: no config.json (not a run directory)")
  with open(path) as f:
    config = ml_collections.ConfigDict(json.load(f))
  task = tasks.get_task(config.task)
  # The state is rebuilt exactly as the trainer built it (same optimizer layout), then restored whole.
  config.opt.total_steps = int(config.train.steps)
  ema = float(config.opt.get("ema_decay", 0.0)) > 0
  graphdef, state = state_lib.init_state(task, config, optim.make_optimizer(config.opt), seed=int(config.seed),
                                         ema=ema)
  ckpt = ckpt_lib.Checkpointer(os.path.join(workdir, "checkpoints"))
  try:
    restored = ckpt.restore(ckpt_lib.abstract_like(state))
  finally:
    ckpt.close()
  params = restored.ema if (use_ema and restored.ema is not None) else restored.params
  model = nnx.merge(graphdef, params, restored.model_state)
  model.eval()
  return config, task, model


def trained_policy(workdir: str, topk: int = 0):
  """Batched greedy policy of a trained reactive/GNM run."""
  _, task, model = load_run(workdir)
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)

  @jax.jit
  def act(params, rest, obs, goal):
    m = nnx.merge(graphdef, params, rest)
    return jnp.argmax(task.logits(m, {"obs": obs, "goal": goal}), -1)

  def policy(obs, goal, active):
    del active
    return np.asarray(act(params, rest, jnp.asarray(obs), jnp.asarray(goal)))

  return policy


def random_policy(seed: int = 0):
  rng = np.random.default_rng(seed)
  return lambda obs, goal, active: rng.integers(0, 7, len(obs))
