"""Closed-loop trials in the simulator: a policy flies B scopes toward B targets in one batched environment.

Per trial, as the paper's Methods define them: success = the final subgoal was switched at the planned
endpoint without a wrong-branch entry on the way; a wrong-branch entry (the tip more than `entry_mm` inside
a branch that is not on the planned route) ends the trial, and the last on-route branch is its endpoint;
maximum generation reached along the route (`sim.planner.route_generation`, as `broncho run` counts it);
action count (switch included); endpoint position.
Frames of every step are kept (optional) for SSIM against the expert's final views.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.actions import NUM_ACTIONS
from broncho_jax.sim import env as env_lib, planner, scene as scene_lib
from broncho_jax.sim.tree import AirwayTree

# policy(obs (B, P+1, H, W, 3) uint8, goal (B, H, W, 3) uint8, active (B,) bool) -> actions (B,) int, or
# (actions, hold (B,) bool) where held rows execute nothing this cycle (the paper's "no action", or waiting for
# the LLM). A policy with a `bind(env)` method is given the batched environment before the first step (the
# hierarchical controller reads plans, subgoal indices and poses from it), and a `trial_extras(i)` method
# adds per-trial fields (decision sources, compute and LLM waiting time) to the results.
Policy = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclasses.dataclass
class TrialResult:
  target: str
  success: bool
  wrong_branch: bool
  max_generation: int
  terminal_generation: int
  actions: int
  endpoint: np.ndarray
  expert_endpoint: np.ndarray
  frames: np.ndarray | None = None     # (T, H, W, 3) uint8 real frames seen, if kept
  action_log: np.ndarray | None = None
  extras: dict = dataclasses.field(default_factory=dict)


def _depth_in_branch(tree: AirwayTree, branch: int, position: np.ndarray) -> float:
  b = tree.branches[branch]
  return float(np.dot(position - np.asarray(b.start), b.direction))


def run_trials(tree: AirwayTree, targets: list[str], policy: Policy, *, history: int = 1,
               max_steps: int = 400, entry_mm: float = 4.0, seed: int = 0, keep_frames: bool = False,
               cfg: env_lib.EnvConfig = env_lib.EnvConfig(), start_offset_mm: float = 0.0,
               start_tilt_deg: float = 0.0, env: env_lib.BatchedEnv | None = None) -> list[TrialResult]:
  """Flies `policy` toward every target at once; returns one TrialResult per target. `env` (a BatchedEnv of
  this tree and config) is reused when given: its plans and goal views are cached, and planning 17 targets
  costs more than flying a short experiment, so a sweep over many policies plans once."""
  if env is None:
    env = env_lib.BatchedEnv(tree, cfg)
  obs = env.reset(list(targets), seed=seed, start_offset_mm=start_offset_mm, start_tilt_deg=start_tilt_deg)
  b = len(targets)
  routes = [p.route for p in env.plans]
  hist = np.repeat(obs["image"][:, None], history + 1, axis=1)   # start: the first frame repeated
  active = np.ones(b, bool)
  wrong = np.zeros(b, bool)
  counts = np.zeros(b, int)
  max_gen = np.zeros(b, int)
  endpoints = np.asarray(obs["position"], np.float64).copy()
  frames = [[obs["image"][i]] for i in range(b)] if keep_frames else None
  logs = [[] for _ in range(b)]
  if hasattr(policy, "bind"):
    policy.bind(env)
  for _ in range(max_steps):
    if not active.any():
      break
    out = policy(hist, obs["goal"], active)
    actions, hold = out if isinstance(out, tuple) else (out, np.zeros(b, bool))
    actions, hold = np.asarray(actions, np.int64), np.asarray(hold, bool)
    if actions.shape != (b,) or actions.min() < 0 or actions.max() >= NUM_ACTIONS:
      raise ValueError(f"policy returned {actions!r}; expected {b} actions in 0..{NUM_ACTIONS - 1}")
    actions = np.where(active, actions, 6)  # finished scopes only "switch" (no motion) while others fly
    obs, info = env.step(actions, hold)
    counts += active & ~hold
    hist = np.concatenate([hist[:, 1:], obs["image"][:, None]], axis=1)
    branches = _containing_all(env, obs["position"])   # one call for every scope, not one per scope
    for i in range(b):
      if not active[i]:
        continue
      if not hold[i]:
        logs[i].append(int(actions[i]))
      if keep_frames:
        frames[i].append(obs["image"][i])
      pos = np.asarray(obs["position"][i], np.float64)
      branch = int(branches[i])
      gen = planner.route_generation(tree, routes[i], branch)
      if gen is not None:
        max_gen[i] = max(max_gen[i], gen)
        endpoints[i] = pos
      elif _depth_in_branch(tree, branch, pos) > entry_mm:
        wrong[i], active[i] = True, False
        continue
      if info["done"][i]:
        active[i] = False
  results = []
  for i, (t, p) in enumerate(zip(targets, env.plans)):
    done = bool(np.asarray(env.done)[i])
    reached = done and not wrong[i] and np.linalg.norm(endpoints[i] - p.subgoal_positions[-1]) <= 4.0
    results.append(TrialResult(
        target=t, success=bool(reached), wrong_branch=bool(wrong[i]), max_generation=int(max_gen[i]),
        terminal_generation=int(tree.branches[p.terminal_branch].generation), actions=int(counts[i]),
        endpoint=endpoints[i], expert_endpoint=np.asarray(p.subgoal_positions[-1], np.float64),
        frames=np.stack(frames[i]) if keep_frames else None, action_log=np.asarray(logs[i], np.int32),
        extras=policy.trial_extras(i) if hasattr(policy, "trial_extras") else {}))
  return results


_containing_jit = jax.jit(jax.vmap(scene_lib.containing_segment, in_axes=(None, 0)))


def _containing_all(env, positions) -> np.ndarray:
  """The branch each scope's tip is in, (B,) int (sim/scene.py `containing_segment`)."""
  out = np.asarray(_containing_jit(env.single.scene, jnp.asarray(positions, jnp.float32)))
  return np.minimum(out, len(env.single.tree) - 1)


def summarize(results: list[TrialResult]) -> dict:
  gens = np.asarray([r.max_generation for r in results], float)
  return {
      "trials": len(results), "success": int(sum(r.success for r in results)),
      "success_rate": float(np.mean([r.success for r in results])),
      "wrong_branch": int(sum(r.wrong_branch for r in results)),
      "mean_generation": float(gens.mean()), "sd_generation": float(gens.std(ddof=1)) if len(gens) > 1 else 0.0,
      "reached_generation_2": int((gens >= 2).sum()),
      "mean_actions": float(np.mean([r.actions for r in results])),
      "max_generation": [int(g) for g in gens],
      "terminal_generation": [r.terminal_generation for r in results],
      "targets": [r.target for r in results],
  }
