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


def trained_logits(workdir: str, quantize: str | None = None):
  """Batched logits `fn(obs (B, P+1, H, W, 3) uint8, goal (B, H, W, 3) uint8) -> (B, 7)` of a trained run.

  `quantize` None runs the training model as trained; a name of `policy_step.QUANTIZATIONS` ("float32",
  "bf16", "int8") runs the deployed weights instead: BatchNorm folded and the kernels in that format, as
  `broncho export --quantize` writes them -- so closed-loop trials measure what the robot would run.
  """
  _, task, model = load_run(workdir)
  if quantize is not None:
    from broncho_jax.models import policy_step   # local: only this path needs the inference preparation
    prepared = policy_step.quantized_params(model, quantize)
    return lambda obs, goal: np.asarray(policy_step.full_forward_logits(prepared, jnp.asarray(obs),
                                                                        jnp.asarray(goal)))
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)

  @jax.jit
  def logits(params, rest, obs, goal):
    m = nnx.merge(graphdef, params, rest)
    return task.logits(m, {"obs": obs, "goal": goal})

  return lambda obs, goal: np.asarray(logits(params, rest, jnp.asarray(obs), jnp.asarray(goal)))


def trained_policy(workdir: str):
  """Batched greedy policy of a trained reactive/GNM run."""
  logits = trained_logits(workdir)

  def policy(obs, goal, active):
    del active
    return np.argmax(logits(obs, goal), -1)

  return policy


def oracle_policy():
  """The expert oracle as a closed-loop method (the paper's human-expert reference): a `run_trials` policy
  that reads each scope's pose from the bound environment and acts as the expert would."""
  return _OraclePolicy()


class _OraclePolicy:
  def bind(self, env) -> None:
    from broncho_jax.sim import oracle as oracle_lib
    self.env = env
    self.carries = [oracle_lib.initial_carry(p.path, jnp.asarray(env.states.position[i]))
                    for i, p in enumerate(env.plans)]

  def decision(self, i: int):
    """The expert's decision (OracleOutput) for scope `i` toward its active subgoal; advances its carry."""
    from broncho_jax.sim import env as env_lib
    plan, sub = self.env.plans[i], int(np.asarray(self.env.subgoal)[i])
    dec, self.carries[i] = env_lib._expert_jit(plan.path, self.carries[i], self.env.states.position[i],
                                               self.env.states.rotation[i], jnp.float32(plan.subgoal_s[sub]),
                                               self.env.cfg.oracle)
    return dec

  def __call__(self, obs, goal, active):
    out = np.full(len(active), 6)
    for i in np.flatnonzero(active):
      out[i] = int(self.decision(i).action)
    return out


def random_policy(seed: int = 0):
  rng = np.random.default_rng(seed)
  return lambda obs, goal, active: rng.integers(0, 7, len(obs))
