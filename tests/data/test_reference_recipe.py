"""`broncho reference`: the recipe's stages run in order from its config, each timed into reference.json, and a
rerun resumes instead of starting again. The stages themselves (dataset builds, the DAgger loop, export) have
their own tests; here they are recorded stand-ins, so what is checked is the wiring of experiments/reference.py.
"""
import json
import os

import pytest

from broncho_jax import configs, export
from broncho_jax.workflows import dagger_loop, reference
from data_pipeline import build


def _stand_ins(monkeypatch, calls: list):
  def fake_build(dataset, scale, data_dir, **kw):
    calls.append(("build", dataset, scale, data_dir))
    return {"instances": 10, "path": os.path.join(data_dir, dataset)}

  def fake_loop(config, workdir, schedule, *, data_dir, eval_targets, eval_steps, seed):
    calls.append(("loop", [r.trees for r in schedule], eval_targets))
    return {"rounds": [{"round": r, "seconds": 1.0} for r in range(len(schedule) + 1)],
            "final": os.path.join(workdir, f"round{len(schedule)}")}

  def fake_export(run, out, **kw):
    calls.append(("export", os.path.basename(run), out))
    return {}

  monkeypatch.setattr(build, "build", fake_build)
  monkeypatch.setattr(dagger_loop, "iterate_schedule", fake_loop)
  monkeypatch.setattr(export, "export_bundle", fake_export)


def test_the_recipe_runs_its_stages_in_order_times_them_and_resumes(tmp_path, monkeypatch):
  calls = []
  _stand_ins(monkeypatch, calls)
  config = configs.load_config(f"experiments/reference.py:cpu,data_dir={tmp_path / 'data'}")
  work, out = str(tmp_path / "ref"), str(tmp_path / "bundle")
  log = reference.run(config, work, out=out)
  assert [c[1] for c in calls if c[0] == "build"] == ["demos_phantoms_dense", "demos_phantoms_relabel",
                                                       "demos_phantoms_branches", "benchmark_phantom_heldout",
                                                       "benchmark_branches_heldout"]
  (loop,) = [c for c in calls if c[0] == "loop"]
  assert loop[1] == [(1, 2, 3, 4, 5, 6)] * 2 + [tuple(range(13, 25)), tuple(range(25, 33))] and loop[2] == []
  assert calls[-1] == ("export", "round4", out)
  assert set(log["stages"]) == {f"build:{b['dataset']}@{b['scale']}" for b in config.builds} | {"dagger", "export"}
  assert log["total_s"] == pytest.approx(sum(s["seconds"] for s in log["stages"].values()), abs=0.2)
  with open(os.path.join(work, "reference.json")) as f:
    assert json.load(f) == log
  # The corpus the rounds train on is the one the builds wrote: round 0's mixture, the branch pairs included.
  mixture = {m["name"]: m["path"] for m in config.agent.input.mixture}
  assert set(mixture) == {"phantoms_dense", "phantoms_relabel", "phantoms_branches"}
  assert all(path.startswith(str(tmp_path / "data")) for path in mixture.values())

  calls.clear()   # a rerun: builds are asked again (each reuses its dataset), the loop and the export are done
  again = reference.run(config, work, out=out)
  assert [c[0] for c in calls] == ["build"] * 5 and again["stages"] == log["stages"]


def test_a_round_with_an_unknown_key_fails_before_any_build(tmp_path, monkeypatch):
  calls = []
  _stand_ins(monkeypatch, calls)
  config = configs.load_config(f"experiments/reference.py:tiny_cpu,data_dir={tmp_path}")
  config.rounds[1]["betta"] = 0.1
  with pytest.raises(ValueError, match=r"rounds\[1\]: unknown keys \['betta'\]"):
    reference.run(config, str(tmp_path / "ref"), out=None)
  assert calls == []


def test_a_round_reweighing_a_recording_not_made_yet_fails_before_any_build(tmp_path, monkeypatch):
  calls = []
  _stand_ins(monkeypatch, calls)
  config = configs.load_config(f"experiments/reference.py:tiny_cpu,data_dir={tmp_path}")
  config.rounds[1]["reweight"] = {"dagger3": 1.0}   # round 2 cannot reweigh round 3's recordings
  with pytest.raises(ValueError, match=r"round 2: reweight names \['dagger3'\]"):
    reference.run(config, str(tmp_path / "ref"), out=None)
  assert calls == []
