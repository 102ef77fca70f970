"""Policies for closed-loop trials: a trained run directory, or a fixed rule (random, constant).

`trained_policy(workdir)` restores the latest checkpoint of a run (train/restore.py) and returns a jitted batched `policy(obs, goal, active) -> actions` (argmax of the logits).
The runtime has its own exported-bundle path; this one is for evaluation inside the training environment.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.formats.bundle import MANIFEST_FILE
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


# ------------------------------------------------------------------------------------------ exported bundles
def is_bundle_dir(path: str) -> bool:
  return bool(path) and os.path.isfile(os.path.join(path, MANIFEST_FILE))


class BundleLogits:
  """Batched logits `fn(obs (B, P+1, H, W, 3), goal (B, H, W, 3)) -> (B, 7)` of an exported bundle, run as the
  robot runs it: the runtime's verified `Policy.step` (batch 1, streaming), one stream state per scope. Each
  call feeds every scope its newest frame (the harness appends one frame per step, as the robot's camera
  does), and the goal embedding is recomputed when a scope's goal view changes. `bind(env)` starts every
  scope's episode afresh."""

  def __init__(self, bundle_dir: str):
    from broncho_jax.runtime.bundle import load_bundle   # the runtime's loader: what is deployed is evaluated
    self.bundle = load_bundle(bundle_dir)
    self.policy = self.bundle.policy
    self.context_size = int(self.bundle.manifest["context_size"])
    self.policy.reset()
    self.initial = self.policy.state   # the episode-start state (device arrays: every scope may share it)
    self.states, self.goals = [], []

  def bind(self, env) -> None:
    self.states, self.goals = [self.initial] * len(env.plans), [None] * len(env.plans)

  def __call__(self, obs, goal):
    obs, goal = np.asarray(obs), np.asarray(goal)
    if len(self.states) != len(obs):
      self.states, self.goals = [self.initial] * len(obs), [None] * len(obs)
    out = np.zeros((len(obs), len(self.policy.actions)), np.float32)
    for i in range(len(obs)):
      changed = self.goals[i] is None or not np.array_equal(self.goals[i], goal[i])
      self.policy.state = self.states[i]
      out[i], _ = self.policy.step(obs[i, -1], goal[i], changed)
      self.states[i], self.goals[i] = self.policy.state, goal[i]
    return out


  def windows(self, obs, goal):
    """Logits of independent windows (offline sets: decisions, benchmark records): each row's stream starts
    afresh and is fed its own window oldest first, so no row sees another row's frames as its history (the
    streaming `__call__` would carry the previous call's frames into the context)."""
    obs, goal = np.asarray(obs), np.asarray(goal)
    out = np.zeros((len(obs), len(self.policy.actions)), np.float32)
    for i in range(len(obs)):
      self.policy.state = self.initial
      for k in range(obs.shape[1]):
        out[i], _ = self.policy.step(obs[i, k], goal[i], k == 0)
    self.states, self.goals = [], []   # the next streaming call starts every scope afresh
    return out


class _GreedyBundle:
  def __init__(self, logits: BundleLogits):
    self.logits = logits

  def bind(self, env) -> None:
    self.logits.bind(env)

  def __call__(self, obs, goal, active):
    del active
    return np.argmax(self.logits(obs, goal), -1)


def policy_logits(source: str):
  """(batched logits fn, observation history P) of a run directory or an exported bundle directory."""
  if is_bundle_dir(source):
    logits = BundleLogits(source)
    return logits, logits.context_size
  return trained_logits(source), restore.history_frames(source)


def window_logits(source: str):
  """(batched logits fn over independent windows `(B, P+1, H, W, 3)`, P) of a run or a bundle: for a run the
  full forward, for a bundle `BundleLogits.windows` (the deployed step, each row from a fresh stream)."""
  if is_bundle_dir(source):
    logits = BundleLogits(source)
    return logits.windows, logits.context_size
  return trained_logits(source), restore.history_frames(source)


def greedy_policy(source: str):
  """(greedy `run_trials` policy, history P) of a run directory or an exported bundle directory."""
  if is_bundle_dir(source):
    logits = BundleLogits(source)
    return _GreedyBundle(logits), logits.context_size
  return trained_policy(source), restore.history_frames(source)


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
