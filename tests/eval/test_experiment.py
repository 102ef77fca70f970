"""A tiny closed-loop experiment end to end: config -> trials of every method -> tables, t-tests, plots."""
import json
import os

import pytest

from broncho_jax import configs
from broncho_jax.eval import experiment
from tests.runtime.conftest import make_tiny_run


def test_tiny_experiment_writes_tables_and_plots_and_resumes(tmp_path, monkeypatch):
  run = make_tiny_run(str(tmp_path / "run"))
  cfg = configs.load_config(f"experiments/closed_loop_phantom.py:tiny,reactive={run},gnm={tmp_path}/missing,"
                            f"dit={tmp_path}/no_world_model,vae=,max_steps=15")
  cfg.world.targets = ["RB1", "LB10"]
  out = experiment.run_experiment(cfg, str(tmp_path / "exp"))
  # A missing critic run is skipped as a missing method's run is (the README's example names neither)
  assert out["skipped"] == [f"critic: dit: no trained run at '{tmp_path}/no_world_model'",
                            f"gnm: no trained run or bundle at '{tmp_path}/missing'"]
  summary = json.load(open(tmp_path / "exp" / "summary.json"))
  assert summary["critic"]["enabled"] is False and "no_world_model" in summary["critic"]["reason"]
  assert set(out["methods"]) == {"expert", "vint", "ours"}
  report = json.load(open(tmp_path / "exp" / "closed_loop.json"))
  assert len(report["trials"]) == 6 and {c["b"] for c in report["comparisons"]} == {"vint", "expert"}
  ssim = [c for c in report["comparisons"] if c["metric"] == "ssim" and c["b"] == "vint"][0]
  assert ssim["n_pairs"] == 2 and (ssim["p"] is None or 0.0 <= ssim["p"] <= 1.0)  # paired by target
  assert out["decision_sources"]["ours"]  # the hierarchy logged where its decisions came from
  for path in out["figures"].values():
    assert os.path.getsize(path) > 1000
  # Per-trial decision logs: one line per hierarchy trial, whose cycles re-summarise to the summary's counts
  rows = [json.loads(line) for line in open(tmp_path / "exp" / "decisions.jsonl")]
  assert sorted((r["method"], r["target"]) for r in rows) == [("ours", "LB10"), ("ours", "RB1")]
  assert all(len(r["cycles"]) >= 1 and {"source", "action", "acceptable"} <= set(r["cycles"][0]) for r in rows)
  from broncho_jax.eval.hierarchy import summarize_components
  for comp, c in summary["components"]["ours"].items():
    per_trial = [summarize_components(r["cycles"]).get(comp, {"accepted": 0, "proposed": 0}) for r in rows]
    assert c["accepted"] == sum(t["accepted"] for t in per_trial) and c["proposed"] == sum(
        t["proposed"] for t in per_trial)

  # Resume: the same command in the same work directory reads every block back and flies nothing
  def no_flying(*a, **k):
    raise AssertionError("a finished block was flown again")
  monkeypatch.setattr(experiment.closed_loop, "run_trials", no_flying)
  again = experiment.run_experiment(cfg, str(tmp_path / "exp"))
  assert again["resumed_blocks"] == sorted(f"{m}__{tree}__seed0" for m in ("expert", "vint", "ours")
                                           for tree in [os.listdir(tmp_path / "exp" / "trials")[0].split("__")[1]])
  assert json.load(open(tmp_path / "exp" / "closed_loop.json"))["trials"] == report["trials"]
  assert again["components"] == summary["components"]
  # ...but a block flown under another step limit is not reused
  cfg.max_steps = 16
  with pytest.raises(AssertionError, match="flown again"):
    experiment.run_experiment(cfg, str(tmp_path / "exp"))


def test_missing_critic_runs_turn_the_critic_off(tmp_path, caplog):
  cfg = configs.load_config(f"experiments/closed_loop_phantom.py:tiny,dit={tmp_path}/wm,vae={tmp_path}/vae")
  critic, info = experiment.load_critic(cfg)
  assert critic is None and info["enabled"] is False
  assert info["reason"] == f"dit: no trained run at '{tmp_path}/wm'; vae: no trained run at '{tmp_path}/vae'"
  assert "critic off" in caplog.text
  cfg = configs.load_config("experiments/closed_loop_phantom.py:tiny,dit=")  # none configured: off, no warning
  assert experiment.load_critic(cfg) == (None, {"enabled": False, "dit_workdir": "", "vae_workdir": "runs/vae_small",
                                                "reason": "no dit_workdir configured"})


def test_methods_from_the_command_line_are_plain_dicts_and_still_run():
  """`--config.methods='[...]'` gives parsed JSON (plain dicts) where a config gives ConfigDicts: both must
  come out with attribute access and the defaults; a method without a kind is refused by its position."""
  from broncho_jax.configs import closed_loop as cl
  from broncho_jax.eval.experiment import method_specs
  plain = [{"name": "expert", "kind": "expert"}, {"name": "vint", "kind": "reactive", "workdir": "bundles/x"}]
  specs = method_specs(plain)
  assert [(s.name, s.kind, s.workdir, dict(s.options)) for s in specs] == [
      ("expert", "expert", "", {}), ("vint", "reactive", "bundles/x", {})]
  cfg = cl.closed_loop_config("phantom", cl.parse_arg("tiny"), {},
                              [cl.method("ours", "ours", "r", hierarchy="paper")])
  (ours,) = method_specs(cfg.methods)
  assert (ours.name, ours.kind, ours.workdir, ours.options.hierarchy) == ("ours", "ours", "r", "paper")
  with pytest.raises(ValueError, match=r"config.methods\[1\]"):
    method_specs([{"name": "a", "kind": "expert"}, {"name": "b"}])


def test_a_damaged_trial_block_is_an_error_naming_its_file(tmp_path):
  import numpy as np
  from broncho_jax.eval import closed_loop, trial_cache
  r = closed_loop.TrialResult(target="RB1", success=True, wrong_branch=False, max_generation=4,
                              terminal_generation=4, actions=3, endpoint=np.ones(3), expert_endpoint=np.zeros(3),
                              frames=np.full((40, 4, 5, 3), 7, np.uint8), action_log=np.array([0, 2, 6]),
                              extras={"llm_calls": 2, "decision_log": ["not kept"]})
  path = trial_cache.block_path(str(tmp_path), "ours/x", "phantom-1000", 0)
  trial_cache.save_block(path, [r, r], "fp")
  (back, _) = trial_cache.load_block(path, "fp")
  assert back.frames.shape == (30, 4, 5, 3) and back.action_log.tolist() == [0, 2, 6]   # SSIM's window only
  assert back.extras == {"llm_calls": 2} and back.endpoint.tolist() == [1.0, 1.0, 1.0]
  assert trial_cache.load_block(path, "another fingerprint") is None
  open(path + ".json", "w").write("{truncated")
  with pytest.raises(ValueError, match=r"ours_x__phantom-1000__seed0\.json: unreadable"):
    trial_cache.load_block(path, "fp")
