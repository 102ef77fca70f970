"""A small reactive agent learns to follow its goal on a two-branch toy set; a goal-blind one cannot.

The toy bifurcation: every frame shows two openings, one left and one right, tinted red and green in a random
order. Each frame appears twice, once with each child's "subgoal view" (a frame filled with that child's
tint), labelled with the bend toward that child. So the frame alone says nothing about the label: only
matching the goal's tint to an opening does. This is the property `branch_choice` measures on the simulator's
branch-contrast pairs (data_pipeline/branch_contrast.py), on data where the answer is known exactly.

The agent is the CPU variant's layout (`tiny_cpu`: conv encoder, transformer, 7-way head), trained with the
shared trainer's jitted step and the task's own loss. The goal-blind agent is the same network whose goal is a
constant grey frame: both records of a pair get the same prediction, which is right for at most one of them,
so its branch choice is at most 0.5, and offline.branch_choice must say so.
"""
from __future__ import annotations

import numpy as np
import optax
import pytest
from ml_collections import ConfigDict

from broncho_jax import actions as A
from broncho_jax.constants import FRAME_HEIGHT, FRAME_WIDTH
from broncho_jax.metrics import offline

TINTS = np.array([[200, 40, 40], [40, 200, 40]], np.uint8)   # red, green


def toy_pairs(n_frames: int, seed: int) -> dict[str, np.ndarray]:
  """2 * n_frames records: (obs (N, 2, H, W, 3), goal, action, acceptable), a frame's two records adjacent."""
  rng = np.random.default_rng(seed)
  yy, xx = np.mgrid[:FRAME_HEIGHT, :FRAME_WIDTH]
  obs, goal, action = [], [], []
  for _ in range(n_frames):
    frame = np.full((FRAME_HEIGHT, FRAME_WIDTH, 3), 110, np.uint8) + rng.integers(0, 20, (1, 1, 3)).astype(np.uint8)
    order = rng.permutation(2)                       # order[0]: tint of the left opening
    cy = FRAME_HEIGHT / 2 + rng.uniform(-6, 6)
    for side, cx in enumerate((FRAME_WIDTH * 0.28, FRAME_WIDTH * 0.72)):
      r = rng.uniform(7, 11)
      disc = (yy - cy) ** 2 + (xx - cx + rng.uniform(-4, 4)) ** 2 < r * r
      frame[disc] = TINTS[order[side]]
    for child, bend in ((0, A.Action.LEFT), (1, A.Action.RIGHT)):
      tint = TINTS[order[child]]
      obs.append(np.stack([frame, frame]))
      goal.append(np.broadcast_to(tint, frame.shape).copy())
      action.append(int(bend))
  action = np.asarray(action, np.int32)
  acceptable = np.zeros((len(action), A.NUM_ACTIONS), bool)
  acceptable[np.arange(len(action)), action] = True
  return {"obs": np.stack(obs), "goal": np.stack(goal), "action": action, "acceptable": acceptable}


def train_and_score(goal_blind: bool, steps: int = 150, batch: int = 32) -> float:
  import jax
  from broncho_jax.models.reactive import reactive_config
  from broncho_jax.train import state as state_lib
  from broncho_jax.train.tasks.reactive import ReactiveTask

  task = ReactiveTask()
  cfg = ConfigDict({"model": reactive_config("tiny_cpu", dropout=0.0, encoder_dropout=0.0).to_dict()})
  tx = optax.adam(3e-3)
  graphdef, state = state_lib.init_state(task, cfg, tx, seed=0)
  step = jax.jit(state_lib.make_train_step(task, graphdef, tx))
  evaluate = jax.jit(state_lib.make_eval_step(task, graphdef))
  train, test = toy_pairs(256, seed=1), toy_pairs(64, seed=2)
  if goal_blind:
    for data in (train, test):
      data["goal"] = np.full_like(data["goal"], 128)
  rng = np.random.default_rng(0)
  for _ in range(steps):
    idx = rng.choice(len(train["action"]), batch, replace=False)
    state, _ = step(state, {k: v[idx] for k, v in train.items()})
  pred = np.asarray(evaluate(state, {"obs": test["obs"], "goal": test["goal"]})["pred"])
  groups = offline.frame_groups(test["obs"][:, -1])
  assert groups.max() + 1 == 64   # every frame's two records were recognised as one pair
  return offline.branch_choice(pred, test["acceptable"], groups)["branch_choice"]


@pytest.mark.parametrize("goal_blind", [False, True])
def test_small_agent_follows_the_goal_and_a_goal_blind_one_cannot(goal_blind):
  score = train_and_score(goal_blind)
  if goal_blind:
    assert score <= 0.55, score     # a pair's two records share the prediction: at most one of them is right
  else:
    assert score >= 0.9, score      # held-out toy frames: it matches the goal's tint to an opening
