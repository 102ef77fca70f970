"""A tiny closed-loop experiment end to end: config -> trials of every method -> tables, t-tests, plots."""
import json
import os

import pytest

from broncho_jax import configs
from broncho_jax.eval import experiment
from tests.runtime.conftest import make_tiny_run


def test_tiny_experiment_writes_tables_and_plots(tmp_path):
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
