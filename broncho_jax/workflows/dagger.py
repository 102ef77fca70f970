"""DAgger data (Ross et al. 2011): the trained agent flies the training phantoms, the expert labels what it sees.

Behaviour cloning trains on the states the expert visits; closed loop, the agent's own small errors (a switch
one step late, a bend too few) lead to states the demonstrations never show (overshot subgoals, a scope facing
the wrong bronchus), and errors compound. DAgger closes the gap: run the current policy, record every state it
visits with the expert's label and acceptable set, add that to the training corpus, train again.

  broncho dagger --run runs/r1 --out data/dagger_r1 --trees 1,2,3,4
  broncho data build --dataset user --source data/dagger_r1 --data-dir data
  # then mix it in: --config.input.mixture='[{"name": "phantoms", ...}, {"name": "dagger", "path": ..., "weight": 1}]'

Each flight is one closed-loop trial of `eval.closed_loop.run_trials` (so a wrong-branch entry ends the
recording as it ends a trial), written as recorded episodes (docs/recorded_format.md; source `dagger`). At each
step the executed action is the expert's with probability `beta` (DAgger's mixing) and the agent's otherwise;
the label is always the expert's. Trees are training phantoms (`generate.phantom_family_seed`), never the held-out
phantom.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from broncho_jax import actions as A
from broncho_jax.sim import airway_gen, pose as pose_lib
from broncho_jax.formats import recorded


class DaggerRecorder:
  """A `run_trials` policy: records (frame, goal, expert label, acceptable set) per scope, executes the
  agent's action (the expert's with probability `beta`)."""

  def __init__(self, agent, out_root: str, tree_id: str, targets: list[str], beta: float, seed: int):
    if not 0.0 <= beta <= 1.0:
      raise ValueError(f"beta must be in [0, 1], got {beta}")
    self.agent, self.out_root, self.tree_id, self.targets = agent, out_root, tree_id, list(targets)
    self.beta, self.rng = float(beta), np.random.default_rng(seed)

  def bind(self, env) -> None:
    from broncho_jax.eval import policies
    self.env = env
    self.expert = policies.oracle_policy()   # the same oracle the harness flies as the "expert" method
    self.expert.bind(env)
    self.writers = [recorded.EpisodeWriter(self.out_root, f"{self.tree_id}_{t}", domain="phantom",
                                           tree_id=self.tree_id, target=t, source="dagger",
                                           extra={"beta": self.beta})
                    for t in self.targets]

  def __call__(self, hist, goal, active):
    proposed = np.asarray(self.agent(hist, goal, active), np.int64)
    out = np.full(len(active), int(A.Action.SWITCH))
    for i in np.flatnonzero(active):
      dec = self.expert.decision(i)
      label, acceptable, sub = int(dec.action), np.asarray(dec.acceptable, bool), int(np.asarray(self.env.subgoal)[i])
      executed = label if self.rng.random() < self.beta else int(proposed[i])
      pos = np.asarray(self.env.states.position[i], np.float64)
      quat = pose_lib.quat_from_matrix(np.asarray(self.env.states.rotation[i], np.float64))
      self.writers[i].add_step(hist[i, -1], goal[i], label, executed_action=executed,
                               acceptable=[a for a in range(A.NUM_ACTIONS) if acceptable[a]],
                               pose=np.concatenate([pos, quat]), subgoal_index=sub)
      out[i] = executed
    return out

  def close(self) -> int:
    """Completes every episode that recorded a step (a scope may end before its first); returns the steps."""
    n = 0
    for w in self.writers:
      if w.num_steps:
        n += w.num_steps
        w.close()
      else:
        w.discard()
    return n


def collect(run: str, out_root: str, tree_seeds: list[int], *, beta: float = 0.0, max_steps: int = 250,
            seed: int = 0, start_offset_mm: float = 2.5, start_tilt_deg: float = 15.0) -> dict:
  """Flies the agent of `run` to every reachable target of each training phantom; returns counts."""
  from broncho_jax.eval import closed_loop, policies
  from data_pipeline import generate
  held = set(generate.EVAL_TREE_SEEDS["phantom"]) | {airway_gen.HELDOUT_PHANTOM_SEED}
  if held & set(tree_seeds):
    raise ValueError(f"trees {sorted(held & set(tree_seeds))} are held out for evaluation")
  t0 = time.time()
  agent = policies.trained_policy(run)
  steps, trials, success = 0, 0, 0
  for k, tree_seed in enumerate(tree_seeds):
    w = generate.world("human", int(tree_seed))
    targets = sorted(w.plans)
    rec = DaggerRecorder(agent, out_root, w.tree.tree_id, targets, beta, seed * 1000 + k)
    try:
      results = closed_loop.run_trials(w.tree, targets, rec, max_steps=max_steps, seed=seed + k,
                                       start_offset_mm=start_offset_mm, start_tilt_deg=start_tilt_deg,
                                       env=w.batched_env())
    finally:
      steps += rec.close()
    trials += len(results)
    success += sum(r.success for r in results)
    print(json.dumps({"tree": w.tree.tree_id, "trials": len(results), "success": sum(r.success for r in results),
                      "steps": steps}), file=sys.stderr, flush=True)
  return {"out": out_root, "trees": list(tree_seeds), "trials": trials, "agent_success": success,
          "steps": steps, "beta": beta, "seconds": round(time.time() - t0, 1)}


def run_from_args(a) -> dict:
  trees = [int(s) for s in a.trees.split(",") if s.strip()]
  return collect(a.run, a.out, trees, beta=a.beta, max_steps=a.max_steps, seed=a.seed)
