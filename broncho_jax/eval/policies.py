"""Policies for closed-loop trials: a trained run directory, or a fixed rule (random, constant).

`trained_policy(workdir)` restores the latest checkpoint of a run (train/restore.py) and returns a jitted batched `policy(obs, goal, active) -> actions` (argmax of the logits).
The runtime has its own exported-bundle path; this one is for evaluation inside the training environment.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.train import restore


def trained_logits(workdir: str, quantize: str | None = None):
  """Batched logits `fn(obs (B, P+1, H, W, 3) uint8, goal (B, H, W, 3) uint8) -> (B, 7)` of a trained run.

  `quantize` None runs the training model as trained; a name of `policy_step.QUANTIZATIONS` ("float32",
  "bf16", "int8") runs the deployed weights instead: BatchNorm folded and the kernels in that format, as
  `broncho export --quantize` writes them -- so closed-loop trials measure what the robot would run.
  """
  _, task, model = restore.load_run(workdir)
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
                                               self.env.cfg.oracle, self.env.single.scene)
    return dec

  def __call__(self, obs, goal, active):
    out = np.full(len(active), 6)
    for i in np.flatnonzero(active):
      out[i] = int(self.decision(i).action)
    return out


def random_policy(seed: int = 0):
  rng = np.random.default_rng(seed)
  return lambda obs, goal, active: rng.integers(0, 7, len(obs))
