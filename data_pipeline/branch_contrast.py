"""Branch-contrast pairs: one live frame near a bifurcation, paired with each child's subgoal view.

Flown demonstrations let the action be (almost) a function of the frame: along one flight the goal changes
little and the frame says where the scope is. At a bifurcation the same frame must give a different bend for
each child, so these pairs leave the goal as the only way to lower the loss (../shared/ANCHORS.md measured it:
a small CNN learns branch choice from them in minutes, from flown demonstrations alone it does not).

For every split on a perturbed expert flight's route, the flight's states in the parent branch within
`BRANCH_WINDOW_MM` of the split are labelled by the oracle toward each child's plan (rollouts.relabel_expert,
the subgoal tracked as if the expert had flown these states toward that plan, with the wall in the labels).
A state is kept when the two children's labels differ. Each kept state is one episode of two steps: the same
frame, goal A with its label and acceptable set, then goal B with its own; `metrics.offline.branch_choice`
finds the pairs as consecutive records showing the same frame, and the trajectory split keeps every pair with
its flight.
"""
from __future__ import annotations

import itertools
from typing import Any, Iterator

import jax
import numpy as np

from broncho_jax.formats import episode as schema
from broncho_jax.sim import appearance as appearance_lib, planner, rollouts
from data_pipeline import generate

BRANCH_WINDOW_MM = 10.0   # how far before a split its states count (the anchor probe's window)


def route_splits(w: generate.World) -> dict[int, list[tuple[int, planner.Plan]]]:
  """parent branch id -> [(child branch id, a plan whose route goes through that child), ...] for every branch
  where at least two children lead to planned targets."""
  out = {}
  for b in w.tree.branches:
    children = []
    for c in b.children:
      plan = next((p for _, p in sorted(w.plans.items()) if c in p.route and b.id in p.route), None)
      if plan is not None:
        children.append((c, plan))
    if len(children) >= 2:
      out[b.id] = children
  return out


def _tracked_labels(w: generate.World, plan: planner.Plan, flight: dict[str, Any], take: int, pad_to: int,
                    ocfg) -> dict[str, np.ndarray]:
  idx = np.minimum(np.arange(pad_to), take - 1)
  rec = rollouts.relabel_expert(plan.path, np.asarray(plan.subgoal_s, np.float32), np.int32(plan.num_subgoals),
                                flight["position"][idx], flight["rotation"][idx], np.full(pad_to, -1, np.int64),
                                ocfg=ocfg, scene=w.scene)
  return {k: np.asarray(v)[:take] for k, v in rec.items()}


def flight_pairs(w: generate.World, flight: dict[str, Any], splits, pad_to: int, ocfg) -> list[dict[str, Any]]:
  """The contrast pairs of one flight: {t, plans (A, B), labels (2,), acceptable (2, 7), goal (2,),
  generation} per kept state."""
  branch = np.asarray(flight["branch"])
  pairs = []
  for parent, children in splits.items():
    end = np.asarray(w.tree.branches[parent].end)
    near = np.flatnonzero((branch == parent) &
                          (np.linalg.norm(flight["position"] - end, axis=-1) <= BRANCH_WINDOW_MM))
    if near.size == 0:
      continue
    take = int(near.max()) + 1
    for (_, pa), (_, pb) in itertools.combinations(children, 2):
      la, lb = (_tracked_labels(w, p, flight, take, pad_to, ocfg) for p in (pa, pb))
      for t in near:
        if la["action"][t] != lb["action"][t]:
          pairs.append({"t": int(t), "plans": (pa, pb), "labels": np.asarray([la["action"][t], lb["action"][t]]),
                        "acceptable": np.stack([la["acceptable"][t], lb["acceptable"][t]]),
                        "goal": np.asarray([la["goal"][t], lb["goal"][t]]),
                        "generation": int(la["generation"][t])})
  return pairs


def contrast_episodes(domain: str, w: generate.World, budget: int, seed: int, cfg: generate.GenConfig, *,
                      source: str, epsilon: float | None = None) -> Iterator[dict[str, Any]]:
  """Two-step pair episodes (module docstring) of perturbed expert flights in `w`: `budget` records (rounded up
  to whole pairs)."""
  rng, base = np.random.default_rng(seed), jax.random.key(seed)
  app = appearance_lib.appearance_for_domain(domain, w.tree.seed)
  virtual = appearance_lib.virtual_appearance()
  splits = route_splits(w)
  if not splits:
    raise ValueError(f"{w.tree.tree_id}: no bifurcation leads to two planned targets")
  remaining, batch = budget, 0
  while remaining > 0:
    if batch > 200:
      raise RuntimeError(f"{w.tree.tree_id}: too few contrast pairs for a budget of {budget}")
    flights = generate._fly_batch(w, rng, generate._fold(base, f"fly{batch}"), cfg, epsilon)
    chosen = []
    for f in flights:
      for p in flight_pairs(w, f, splits, cfg.max_steps, cfg.env.oracle):
        if remaining <= 0:
          break
        chosen.append((f, p, min(remaining, 2)))   # an odd budget ends on one half pair (the metric skips it)
        remaining -= 2
    if chosen:
      pos = np.stack([f["position"][p["t"]] for f, p, _ in chosen])
      rot = np.stack([f["rotation"][p["t"]] for f, p, _ in chosen])
      keys = generate._split(generate._fold(base, f"frames{batch}"), max(len(chosen), 64))[:len(chosen)]
      frames = generate.render_uint8(w, pos, rot, app, keys, style="real", chunk=cfg.render_chunk)
      for k, (f, p, n) in enumerate(chosen):
        views = [generate._goal_views(w, plan, "virtual", virtual, seed, cfg.render_chunk) for plan in p["plans"]]
        flight_id = f"{source}/{w.tree.tree_id}/{seed}-{batch}-{f['slot']}"
        ep = schema.make_episode(
            np.repeat(frames[k:k + 1], n, axis=0), np.stack([views[i][p["goal"][i]] for i in range(n)]),
            p["labels"][:n], acceptable=p["acceptable"][:n],
            pose=np.repeat(generate._poses(pos[k:k + 1], rot[k:k + 1]), n, 0),
            generation=np.full(n, p["generation"]), subgoal_index=p["goal"][:n], domain=domain,
            tree_id=w.tree.tree_id, target="|".join(plan.target for plan in p["plans"]),
            trajectory_id=f"{flight_id}/pair-{p['t']}-{'-'.join(plan.target for plan in p['plans'])}",
            source=source)
        ep["parent_trajectory"] = flight_id   # a flight's pairs fall on one side of the split (sources.split_key)
        yield ep
    batch += 1
