"""DAgger collection: the agent's flight is recorded with the expert's labels, and builds as a user dataset."""
import json
import os

import numpy as np
import pytest

from broncho_jax import actions as A
from broncho_jax.eval import closed_loop
from broncho_jax.formats import recorded
from data_pipeline import build, tfds_io
from broncho_jax.workflows import dagger


def _forward_agent(hist, goal, active):
  return np.zeros(len(active), np.int64)   # always forward: its flights leave the expert's path quickly


def test_recorder_records_expert_labels_while_the_agent_flies(small_tree, tmp_path):
  root = str(tmp_path / "dagger")
  rec = dagger.DaggerRecorder(_forward_agent, root, "small", ["RB4", "RB1"], beta=0.0, seed=0)
  results = closed_loop.run_trials(small_tree, ["RB4", "RB1"], rec, max_steps=60)
  steps = rec.close()
  assert steps == sum(r.actions for r in results) > 0   # one recorded step per executed action
  eps = list(recorded.iter_recorded(root))
  labels = np.concatenate([ep["action"] for ep in eps])
  executed = np.concatenate([ep["executed_action"] for ep in eps])
  acceptable = np.concatenate([ep["acceptable"] for ep in eps])
  assert (executed == A.Action.FORWARD).all()               # beta 0: the agent's actions were executed
  assert (labels != A.Action.FORWARD).any()                 # ... and the expert disagreed somewhere
  assert acceptable[np.arange(len(labels)), labels].all()   # every label in its acceptable set
  meta = json.load(open(os.path.join(root, "small_RB4", "episode.json")))
  assert meta["source"] == "dagger" and meta["target"] == "RB4"

  out = build.build_user(root, str(tmp_path / "data"))
  source, episodes = tfds_io.open_step_dataset(out["path"])
  assert len(source) == steps and len(episodes) == len(eps)


def test_beta_one_flies_the_expert_and_bad_arguments_are_refused(small_tree, tmp_path):
  rec = dagger.DaggerRecorder(_forward_agent, str(tmp_path / "d"), "small", ["RB4"], beta=1.0, seed=0)
  res = closed_loop.run_trials(small_tree, ["RB4"], rec, max_steps=200)
  rec.close()
  ep = next(recorded.iter_recorded(str(tmp_path / "d")))
  assert (ep["executed_action"] == ep["action"]).all() and res[0].success
  with pytest.raises(ValueError, match="beta"):
    dagger.DaggerRecorder(_forward_agent, str(tmp_path / "e"), "small", ["RB4"], beta=1.5, seed=0)
  with pytest.raises(ValueError, match="held out"):
    dagger.collect("unused", str(tmp_path / "f"), [1000])
