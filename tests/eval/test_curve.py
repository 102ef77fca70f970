"""The hierarchy curve end to end (tiny), and the decision log's per-component summary."""
import json

import numpy as np

from broncho_jax import configs
from broncho_jax.eval import closed_loop, controllable, experiment, hierarchy
from broncho_jax.sim import airway_gen


def test_summarize_components_counts_proposals_acceptance_and_expert_agreement():
  log = [{"source": "reactive", "action": 0, "acceptable": True, "proposals": {"reactive": 0}},
         {"source": "dense_preop", "action": 3, "acceptable": True, "proposals": {"reactive": 0, "dense_preop": 3}},
         {"source": "dense_preop", "action": 2, "acceptable": False, "proposals": {"reactive": 3, "dense_preop": 2}},
         {"source": "preop_rejected", "action": None, "acceptable": None, "proposals": {"reactive": 1, "preop": 4}},
         {"source": "hold", "action": None, "acceptable": None, "proposals": {"reactive": 1}}]
  out = hierarchy.summarize_components(log)
  assert out["reactive"] == {"proposed": 5, "accepted": 1, "rejected": 4, "acceptable_when_accepted": 1.0}
  assert out["dense_preop"] == {"proposed": 2, "accepted": 2, "rejected": 0, "acceptable_when_accepted": 0.5}
  assert out["preop"] == {"proposed": 1, "accepted": 0, "rejected": 1, "acceptable_when_accepted": None}
  assert "hold" not in out and "preop_rejected" not in out


def test_tiny_curve_writes_rows_that_match_an_independent_flight(tmp_path):
  # The errors as the command line gives them (plain dicts, not the config's ConfigDicts): the same one row.
  cfg = configs.apply_overrides(configs.load_config("experiments/hierarchy_curve.py:tiny"),
                                ['--config.errors=[{"kind": "random", "rates": [0.3]}]'])
  assert isinstance(cfg.errors[0], dict)
  out = experiment.run_experiment(cfg, str(tmp_path))
  rows = json.load(open(tmp_path / "curve.json"))["rows"]
  assert [(r["error_kind"], r["error_rate"], r["method"], r["n"]) for r in rows] == [
      ("random", 0.3, m, 1) for m in ("reactive", "paper", "ours")]
  assert (tmp_path / "curve.png").stat().st_size > 1000 and out["rows"] == rows
  # The reactive row, flown again without the controller: the agent's argmax, same seed, same tree.
  agent = controllable.ControllableReactive("random", 0.3, rank=2, seed=0)

  class Greedy:
    def bind(self, env):
      agent.bind(env)

    def __call__(self, obs, goal, active):
      return np.argmax(agent(obs, goal), -1)

  tree = airway_gen.tree_for("human", 1000)
  (r,) = closed_loop.run_trials(tree, ["RB1"], Greedy(), max_steps=int(cfg.max_steps), seed=0)
  reactive = rows[0]
  assert reactive["success"] == float(r.success) and reactive["max_generation"] == float(r.max_generation)
  comps = out["components"]["random/0.3/reactive"]["reactive"]
  assert comps["proposed"] == comps["accepted"] == r.actions      # alone, the agent decides every cycle
  assert 0.0 < comps["acceptable_when_accepted"] < 1.0            # 30 % of its cycles were made wrong
  ours = out["components"]["random/0.3/ours"]
  assert ours["reactive"]["proposed"] == ours["reactive"]["accepted"] + ours["reactive"]["rejected"]
