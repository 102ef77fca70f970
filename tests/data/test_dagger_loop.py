"""`broncho dagger-loop`: a round flies the last round's agent, builds its recordings, adds them to the mixture and
fine-tunes from the last round's weights; the log has a row per round and a finished loop is not redone.

The flights are real (the tiny agent of round 0 flown by `run_trials` through the real `DaggerRecorder`, the expert
labelling), on the small tree instead of a training phantom (planning a whole phantom's 17 targets costs a
minute), and round 0 is a tiny run directory that the loop must find complete and leave alone.
"""
import json
import os

import jax
import numpy as np
from flax import nnx

from broncho_jax import configs
from broncho_jax.eval import closed_loop, policies
from broncho_jax.train import restore
from broncho_jax.workflows import dagger, dagger_loop
from tests.runtime.conftest import make_tiny_run


def test_one_round_flies_aggregates_and_fine_tunes_from_the_last_round(small_tree, tmp_path, monkeypatch):
  work, data = str(tmp_path / "loop"), str(tmp_path / "data")
  round0 = make_tiny_run(os.path.join(work, "round0"))
  config = configs.load_config("experiments/reactive.py:tiny,fusion=late")
  # Round 0's own corpus is not built here: weight 0 drops it, so round 1 trains on its recordings alone.
  config.input.mixture = [{"name": "base", "path": "/not/built", "weight": 0.0}]
  config.evals = {}
  calls = []

  def collect(run, out, trees, *, beta, max_steps, seed):
    calls.append((run, beta))
    rec = dagger.DaggerRecorder(policies.trained_policy(run), out, "small", ["RB4", "RB1"], beta, seed)
    results = closed_loop.run_trials(small_tree, ["RB4", "RB1"], rec, max_steps=max_steps)
    return {"out": out, "trials": len(results), "agent_success": sum(r.success for r in results),
            "steps": rec.close(), "beta": beta}

  monkeypatch.setattr(dagger, "collect", collect)
  log = dagger_loop.iterate(config, work, rounds=1, trees=[1], round_steps=2, data_dir=data, beta=0.4,
                            max_steps=30, eval_targets=None)
  assert calls == [(round0, 0.4)]                          # round 1 flew round 0's agent with beta_1 = beta
  assert [r["round"] for r in log["rounds"]] == [0, 1] and log["final"].endswith("round1")
  row = log["rounds"][1]
  assert row["instances_added"] == row["collect"]["steps"] > 0   # every recorded step became an instance
  cfg1 = restore.read_config(row["run"])
  assert cfg1.init_from == round0 and cfg1.train.steps == 2
  assert [m["name"] for m in cfg1.input.mixture] == ["base", "dagger1"]
  # Fine-tuned: it started from round 0's weights (init_from) and moved away from them in 2 steps.
  _, _, m0 = restore.load_run(round0)
  _, _, m1, step = restore.load_run(row["run"], with_step=True)
  p0, p1 = (jax.tree.leaves(nnx.state(m, nnx.Param)) for m in (m0, m1))
  assert step == 2 and any(not np.array_equal(a, b) for a, b in zip(p0, p1))
  assert json.load(open(os.path.join(work, "dagger.json")))["final"] == log["final"]

  calls.clear()   # run again: every round is complete and logged, nothing is flown or trained anew
  again = dagger_loop.iterate(config, work, rounds=1, trees=[1], round_steps=2, data_dir=data, beta=0.4,
                              max_steps=30, eval_targets=None)
  assert calls == [] and [r["round"] for r in again["rounds"]] == [0, 1]
