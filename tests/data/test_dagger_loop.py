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
import pytest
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


def test_a_schedule_sets_each_rounds_trees_and_beta_adds_corpora_and_reweighs_older_rounds(small_tree, tmp_path,
                                                                                             monkeypatch):
  # The reference recipe's shape (experiments/reference.py): a later round flies other trees at its own beta,
  # brings in a corpus (the branch pairs) and weighs the older rounds' recordings down.
  work, data = str(tmp_path / "loop"), str(tmp_path / "data")
  make_tiny_run(os.path.join(work, "round0"))
  config = configs.load_config("experiments/reactive.py:tiny,fusion=late")
  config.input.mixture = [{"name": "base", "path": "/not/built", "weight": 0.0}]
  config.evals = {}
  calls = []

  def collect(run, out, trees, *, beta, max_steps, seed):
    calls.append((os.path.basename(run), list(trees), beta, max_steps, seed))
    rec = dagger.DaggerRecorder(policies.trained_policy(run), out, "small", ["RB4"], beta, seed)
    results = closed_loop.run_trials(small_tree, ["RB4"], rec, max_steps=max_steps)
    return {"out": out, "trials": len(results), "agent_success": 0, "steps": rec.close(), "beta": beta}

  monkeypatch.setattr(dagger, "collect", collect)
  bad = [dagger_loop.Round((1,), 0.3, 2, 20), dagger_loop.Round((2,), 0.1, 2, 20, reweight=(("dagger9", 1.0),))]
  first = [dagger_loop.Round((1,), 0.3, 2, 20, weight=6.0)]
  log = dagger_loop.iterate_schedule(config, work, first, data_dir=data)
  round1 = restore.read_config(log["final"]).input.mixture
  extra = {"name": "pairs", "path": round1[-1]["path"], "weight": 5.0}   # any built dataset stands in
  schedule = first + [dagger_loop.Round((2, 3), 0.1, 2, 25, weight=8.0, add=(extra,),
                                        reweight=(("dagger1", 4.0),), seed=7)]
  with pytest.raises(ValueError, match=r"round 2: reweight names \['dagger9'\], not in the mixture"):
    dagger_loop.iterate_schedule(config, str(tmp_path / "other"), bad, data_dir=data)
  assert not os.path.exists(tmp_path / "other")           # refused before anything was trained or flown
  log = dagger_loop.iterate_schedule(config, work, schedule, data_dir=data)
  assert calls[0] == ("round0", [1], 0.3, 20, 1)          # seed: the loop's seed + the round number
  assert calls[-1] == ("round1", [2, 3], 0.1, 25, 7)      # round 2: its own trees, beta, flight length, seed
  mix = restore.read_config(log["final"]).input.mixture
  assert [(m["name"], m["weight"]) for m in mix] == [("base", 0.0), ("dagger1", 4.0), ("pairs", 5.0),
                                                      ("dagger2", 8.0)]
