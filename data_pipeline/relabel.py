"""Goal relabelling of expert flights: the same visited states, labelled by the expert toward other goals.

Why. In a flown demonstration the goal changes only when the expert switches, and the action is almost a
function of the frame alone (centre the lumen, go forward). A policy trained on it can score well offline while
ignoring its goal, and it then fails exactly where the goal decides: the switch (is the view the subgoal's
yet?) and the bifurcations (which lumen is the subgoal's?). A trained agent measured here turned the same way at
the carina for every target. Relabelling puts the same frames under different goals with different labels, so
the only way to fit them is to read the goal:

- next goal: each state labelled toward the subgoal after its own (`min(j + 1, last)`), the situation of an
  agent that switched early. Beside the flown sample (switch at the subgoal's view) it gives the same frame with
  a later goal and a motion label: switch is "the view matches the goal", not "this place".
- other targets: the states labelled toward another target's plan in the same tree, while they are on that
  plan's route. Where the two routes part, the same frames now carry the other branch's subgoal and the bend
  toward it (and, once the flight has turned, the bend back), so the turn at a bifurcation must follow the goal.
  Only the window from the first state whose goal differs from the flown one is kept: before it both plans
  share subgoals and the labels would repeat the flight's.

Labels come from the oracle (`rollouts.relabel_expert`), the same expert that labels every other dataset, with
its own tracked progress along the other plan's path. The flight's frames are reused, so relabelled instances
cost no rendering. Pure numpy here; the label scan is jitted once for a fixed padded length.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from broncho_jax.sim import planner, rollouts

# Subgoal poses closer than this are the same subgoal (shared by two plans before their routes part).
SAME_SUBGOAL_MM = 0.5


def _labels(plan: planner.Plan, flight: dict[str, Any], take: int, fixed_goal: np.ndarray, pad_to: int, ocfg,
            scene=None):
  """The relabel scan over the first `take` states of a flight, padded to `pad_to` (one compile)."""
  idx = np.minimum(np.arange(pad_to), take - 1)
  fixed = np.concatenate([fixed_goal[:take], np.full(pad_to - take, -1, np.int64)])
  rec = rollouts.relabel_expert(plan.path, np.asarray(plan.subgoal_s, np.float32), np.int32(plan.num_subgoals),
                                flight["position"][idx], flight["rotation"][idx], fixed, ocfg=ocfg, scene=scene)
  return {k: np.asarray(v)[:take] for k, v in rec.items()}


def _segment(kind: str, flight: dict[str, Any], plan: planner.Plan, labels: dict[str, np.ndarray], start: int,
             stop: int) -> dict[str, Any]:
  """A flight-like dict (the fields `generate._flight_episode` reads) for states [start, stop)."""
  cut = slice(start, stop)
  return {"kind": kind, "plan": plan, "start": start,
          "position": flight["position"][cut], "rotation": flight["rotation"][cut],
          "executed": flight["executed"][cut], "contact": flight["contact"][cut],
          "action": labels["action"][cut], "acceptable": labels["acceptable"][cut],
          "subgoal": labels["goal"][cut], "generation": labels["generation"][cut]}


def next_goal_segment(flight: dict[str, Any], take: int, pad_to: int, ocfg, scene=None) -> dict[str, Any] | None:
  """The flight's states before its last subgoal, each labelled toward the subgoal after its own."""
  plan = flight["plan"]
  sub = np.asarray(flight["subgoal"][:take], np.int64)
  stop = int(np.searchsorted(sub, plan.num_subgoals - 1))   # subgoal indices never decrease along a flight
  if stop == 0:
    return None
  labels = _labels(plan, flight, stop, sub + 1, pad_to, ocfg, scene)
  return _segment("next", flight, plan, labels, 0, stop)


def other_target_segment(flight: dict[str, Any], take: int, other: planner.Plan, pad_to: int,
                         ocfg, scene=None) -> dict[str, Any] | None:
  """The flight's states on `other`'s route, labelled toward `other`'s subgoals, from where its goal differs."""
  on_route = np.isin(np.asarray(flight["branch"][:take]), list(other.route))
  stop = take if on_route.all() else int(np.argmin(on_route))   # the first state off the other route
  if stop < 2:
    return None
  labels = _labels(other, flight, stop, np.full(stop, -1, np.int64), pad_to, ocfg, scene)
  own = flight["plan"].subgoal_positions[np.asarray(flight["subgoal"][:stop], np.int64)]
  theirs = other.subgoal_positions[labels["goal"]]
  differs = np.linalg.norm(own - theirs, axis=-1) > SAME_SUBGOAL_MM
  if not differs.any():
    return None
  start = max(int(np.argmax(differs)) - 1, 0)   # one state before, so the window starts with its context
  return _segment(other.target, flight, other, labels, start, stop)


def flight_relabels(plans: dict[str, planner.Plan], flight: dict[str, Any], take: int, rng: np.random.Generator,
                    *, next_goal: float, other_targets: int, pad_to: int, ocfg, scene=None) -> list[dict[str, Any]]:
  """Relabelled segments of one flight (its first `take` states): a next-goal segment with probability
  `next_goal`, and one segment toward each of `other_targets` other targets drawn from `plans`. With the
  `scene` the labels keep the tip off the wall as the flights' own labels do (oracle.wall_guard)."""
  out = []
  if next_goal > 0 and rng.random() < next_goal:
    seg = next_goal_segment(flight, take, pad_to, ocfg, scene)
    if seg is not None:
      out.append(seg)
  others = [t for t in sorted(plans) if t != flight["plan"].target]
  if other_targets > 0 and others:
    for t in rng.choice(others, size=min(other_targets, len(others)), replace=False):
      seg = other_target_segment(flight, take, plans[str(t)], pad_to, ocfg, scene)
      if seg is not None:
        out.append(seg)
  return out
