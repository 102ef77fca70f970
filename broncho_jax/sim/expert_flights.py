"""Expert flights over a whole target set: the simulator's own acceptance test and the demos' source.

`fly_expert` plans every target of a tree and flies the oracle closed-loop toward all of them in one
batched, jitted rollout (geometry only, no rendering), returning per-step records and the figures the
sim issue reports: targets reached, wall penetrations, contacts and the maximum generation per trajectory.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from broncho_jax.sim import airway_gen, env as env_lib, planner, rollouts
from broncho_jax.sim.scene import Scene, lumen_sdf, scene_from_tree
from broncho_jax.sim.tree import AirwayTree


@dataclasses.dataclass
class FlightSet:
  tree: AirwayTree
  scene: Scene
  plans: list[planner.Plan]
  records: dict[str, np.ndarray]   # each (B, T, ...)
  done: np.ndarray                 # (B,) the final subgoal was switched
  final_position: np.ndarray       # (B, 3)

  def summary(self, cfg: env_lib.EnvConfig) -> dict:
    valid = self.records["valid"]
    sdf = jax.vmap(jax.vmap(lambda x: lumen_sdf(self.scene, x, cfg.scope.blend_mm)))(self.records["position"])
    # A penetration is a visited tip position closer to the wall than the tip radius less the wall's give:
    # the kinematics must make this impossible, so the count checks it rather than assumes it.
    pen = (np.asarray(sdf) > -cfg.scope.clearance_mm + 1e-3) & valid
    reached = []
    for i, p in enumerate(self.plans):
      d = np.linalg.norm(self.final_position[i] - p.subgoal_positions[-1])
      reached.append(bool(self.done[i]) and d <= 2 * cfg.scope.translation_mm)
    gens = [int(self.records["generation"][i][valid[i]].max()) for i in range(len(self.plans))]
    return {
        "reached": int(sum(reached)),
        "total": len(self.plans),
        "penetrations": int(pen.sum()),
        "max_generation": gens,
        "contacts": int((self.records["contact"] & valid).sum()),
        "actions": [int(v.sum()) for v in valid],
        "targets": [p.target for p in self.plans],
        "terminal_generation": [int(self.tree.branches[p.terminal_branch].generation) for p in self.plans],
    }


def fly_expert(tree: AirwayTree | None = None, targets=airway_gen.DEFAULT_PHANTOM_TARGETS,
               cfg: env_lib.EnvConfig = env_lib.EnvConfig(), start_offsets=None, start_tilts=None,
               epsilon: float = 0.0, seed: int = 0, plans: list[planner.Plan] | None = None,
               miss_switch: float = 0.0) -> FlightSet:
  """Plan each target and fly the expert to all of them at once.

  Optional per-target start offsets (mm) / tilts (deg), and `epsilon`-perturbed execution seeded by `seed`
  (see `rollouts.rollout_expert`). Pass `plans` to reuse plans made earlier for the same tree.
  """
  tree = airway_gen.default_phantom() if tree is None else tree
  scene = scene_from_tree(tree)
  if plans is None:
    branches = airway_gen.plan_target_branches(tree, targets)
    plans = [planner.make_plan(tree, scene, t, branches[t], cfg.plan, cfg.scope, cfg.oracle) for t in targets]
  paths, sub_s, counts, states = env_lib.stack_plans(plans, start_offsets, start_tilts)
  keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), 17), len(plans))
  rec, final, done = rollouts.rollout_expert(scene, paths, sub_s, counts, states, keys, epsilon, miss_switch,
                                             steps=cfg.max_steps, spec=cfg.scope, ocfg=cfg.oracle)
  rec = {k: np.asarray(v) for k, v in jax.device_get(rec).items()}
  return FlightSet(tree, scene, plans, rec, np.asarray(done), np.asarray(final.position))
