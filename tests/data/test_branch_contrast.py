"""Branch-contrast pairs (data_pipeline/branch_contrast.py) on a small tree: every episode is one frame shown with
two children's subgoal views, labelled differently toward each, and the split keeps a flight's pairs together."""
import dataclasses

import numpy as np
import pytest

from broncho_jax.formats import episode as schema
from broncho_jax.sim import airway_gen, planner
from broncho_jax.sim.scene import scene_from_tree
from data_pipeline import branch_contrast, generate

TARGETS = ("RB1", "RB4", "LB10")


@pytest.fixture(scope="module")
def pairs(small_tree):
  scene = scene_from_tree(small_tree)
  branches = airway_gen.plan_target_branches(small_tree, TARGETS)
  plans = {t: planner.make_plan(small_tree, scene, t, branches[t]) for t in TARGETS}
  w = generate.World(small_tree, scene, plans, np.asarray(small_tree.root.end, np.float32))
  cfg = dataclasses.replace(generate.GenConfig(), flights_per_batch=4, max_steps=300)
  return w, list(branch_contrast.contrast_episodes("phantom", w, 12, seed=3, cfg=cfg, source="test"))


def test_splits_are_the_bifurcations_that_lead_to_two_targets(pairs):
  w, _ = pairs
  splits = branch_contrast.route_splits(w)
  carina = w.tree.root.id
  assert carina in splits, "the carina parts the right-lung targets from LB10"
  for parent, children in splits.items():
    assert len({c for c, _ in children}) == len(children) >= 2
    for child, plan in children:
      assert w.tree.branches[child].parent == parent and child in plan.route and parent in plan.route


def test_each_episode_is_one_frame_under_two_goals_with_different_labels(pairs):
  w, episodes = pairs
  assert sum(len(ep["action"]) for ep in episodes) == 12
  for ep in episodes:
    schema.validate_episode(ep, ep["trajectory_id"])
    schema.check_acceptable_sets(ep["acceptable"], ep["trajectory_id"])
    assert len(ep["action"]) == 2
    np.testing.assert_array_equal(ep["observation/image"][0], ep["observation/image"][1])
    assert not np.array_equal(ep["observation/goal"][0], ep["observation/goal"][1]), "each child's own view"
    assert ep["action"][0] != ep["action"][1]
    assert len(set(ep["target"].split("|"))) == 2
    assert ep["trajectory_id"].startswith(ep["parent_trajectory"] + "/pair-")
