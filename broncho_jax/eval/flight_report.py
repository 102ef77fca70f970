"""Closed-loop flights of a trained policy with the expert's view of every step it took.

  broncho flight-report --run runs/r1 [--max-steps 400] [--json out.json] [--quantize int8]

Flies the run's greedy policy to the 17 segmental targets of the held-out phantom (seed 1000, the harness
`broncho eval` uses: `closed_loop.run_trials`) and, beside each action, asks the oracle what it would accept
from that pose toward the active subgoal. Prints the trial summary (success, mean max generation, how many
reach generation 2) and where flights go wrong: the share of actions in the expert's set, switches (due and
taken, taken early) and, per target, the generation reached and the subgoal the flight ended on. Offline
accuracy cannot show these: an agent can score 0.8 on single pairs and still never switch.
"""
from __future__ import annotations

import json
import sys

import numpy as np

from broncho_jax.actions import Action, NUM_ACTIONS
from broncho_jax.eval import closed_loop, policies
from broncho_jax.sim import airway_gen


class ExpertAnnotated:
  """A `run_trials` policy: greedy argmax of `logits_fn`, logging the oracle's decision at every active step."""

  def __init__(self, logits_fn):
    self.logits_fn, self.rows, self.t = logits_fn, [], 0

  def bind(self, env) -> None:
    self.env = env
    self.oracle = policies.oracle_policy()
    self.oracle.bind(env)

  def __call__(self, obs, goal, active):
    actions = np.argmax(self.logits_fn(obs, goal), -1)
    sub = np.asarray(self.env.subgoal)
    for i in np.flatnonzero(active):
      d = self.oracle.decision(int(i))
      self.rows.append({"t": self.t, "trial": int(i), "subgoal": int(sub[i]), "action": int(actions[i]),
                        "expert": int(d.action), "acceptable": np.asarray(d.acceptable, bool).tolist(),
                        "remaining_mm": float(d.remaining_mm)})
    self.t += 1
    return actions


def step_report(rows: list[dict]) -> dict:
  """Agreement with the expert over all steps flown, and the switch behaviour."""
  if not rows:
    return {"steps": 0}
  acc = np.asarray([r["acceptable"] for r in rows], bool)
  act = np.asarray([r["action"] for r in rows], np.int64)
  ok = acc[np.arange(len(act)), act]
  due, taken = acc[:, Action.SWITCH], act == Action.SWITCH
  return {"steps": len(rows), "in_expert_set": float(ok.mean()),
          "switch_due": int(due.sum()), "switch_taken_when_due": int((due & taken).sum()),
          "switch_taken": int(taken.sum()), "switch_taken_early": int((taken & ~due).sum()),
          "actions": np.bincount(act, minlength=NUM_ACTIONS).tolist()}


def fly_policy(tree, targets: list[str], logits_fn, max_steps: int = 400, seed: int = 0) -> dict:
  """Flies `logits_fn(obs, goal) -> (B, 7)` greedily to `targets` in `tree`; the report `fly` returns."""
  policy = ExpertAnnotated(logits_fn)
  results = closed_loop.run_trials(tree, targets, policy, max_steps=max_steps, seed=seed)
  per_trial = []
  for i, r in enumerate(results):
    mine = [row for row in policy.rows if row["trial"] == i]
    per_trial.append({"target": r.target, "success": r.success, "wrong_branch": r.wrong_branch,
                      "max_generation": r.max_generation, "terminal_generation": r.terminal_generation,
                      "actions": r.actions, "last_subgoal": mine[-1]["subgoal"] if mine else 0,
                      **{k: v for k, v in step_report(mine).items() if k in ("in_expert_set", "switch_taken")}})
  return {"max_steps": max_steps, "summary": closed_loop.summarize(results), "steps": step_report(policy.rows),
          "trials": per_trial}


def fly(run: str, targets: list[str] | None = None, max_steps: int = 400, seed: int = 0,
        quantize: str | None = None) -> dict:
  """A trained run flown to `targets` (default: the 17 segmental targets) in the held-out phantom.
  `quantize` flies the deployed weights in that format (see `policies.trained_logits`)."""
  targets = list(airway_gen.DEFAULT_PHANTOM_TARGETS) if targets is None else targets
  logits = policies.trained_logits(run, quantize)
  report = fly_policy(airway_gen.heldout_phantom(), targets, logits, max_steps, seed)
  return {"run": run, "quantize": quantize, **report}


def run_from_args(args) -> dict:
  """`broncho flight-report`: the summary (returned, one JSON line on stdout), per-target lines on stderr."""
  report = fly(args.run, [t for t in args.targets.split(",") if t] or None, args.max_steps,
               quantize=args.quantize)
  s = report["summary"]
  for t in report["trials"]:
    print(f"{t['target']:7s} gen {t['max_generation']}/{t['terminal_generation']} "
          f"{'success' if t['success'] else 'wrong branch' if t['wrong_branch'] else 'stopped'} "
          f"actions {t['actions']} subgoal {t['last_subgoal']} in-set {t.get('in_expert_set', 0):.2f}",
          file=sys.stderr)
  if args.json:
    with open(args.json, "w") as f:
      json.dump(report, f, indent=1)
  return {**{k: s[k] for k in ("trials", "success", "wrong_branch", "mean_generation", "sd_generation",
                               "reached_generation_2", "mean_actions")}, "steps": report["steps"]}
