"""`broncho reference`: the reference agent trained from nothing, in one command (experiments/reference.py).

  broncho reference --config experiments/reference.py:cpu,data_dir=data --workdir runs/ref --out bundles/new_ref

Builds the recipe's datasets, trains round 0, runs its DAgger schedule (`dagger_loop.iterate_schedule`) and
exports the last round. Every stage's wall time goes to `W/reference.json` as it ends, with the total, so the
issue's "trained from scratch in at most 2 hours" is read off the run itself. A rerun resumes: a built dataset
is reused (the build's own check), a finished round is skipped (the loop's), an existing bundle is kept. A
stage recorded once keeps its time; one cut short is timed again from where it resumed (the loop's rows in
`dagger.json` keep each finished round's own time), so `total_s` is the honest figure only for a run that went
through without a stop.
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

from broncho_jax.workflows import dagger_loop


def _schedule(config) -> list[dagger_loop.Round]:
  """`config.rounds` (plain dicts in the config) as `dagger_loop.Round`s; a key left out takes Round's default."""
  known = {f.name for f in dataclasses.fields(dagger_loop.Round)}
  rounds = []
  for k, r in enumerate(config.rounds):
    extra = set(r) - known
    if extra:
      raise ValueError(f"config rounds[{k}]: unknown keys {sorted(extra)} (known: {sorted(known)})")
    r = dict(r)
    r["trees"] = tuple(int(t) for t in r["trees"])
    if "add" in r:
      r["add"] = tuple(dict(m) for m in r["add"])
    if "reweight" in r:
      r["reweight"] = tuple((str(n), float(w)) for n, w in dict(r["reweight"]).items())
    rounds.append(dagger_loop.Round(**r))
  return rounds


class _Log:
  """`W/reference.json`: stage name -> seconds (and what the stage returned), rewritten atomically."""

  def __init__(self, path: str):
    self.path = path
    self.data = {"stages": {}}
    if os.path.isfile(path):
      with open(path) as f:
        self.data = json.load(f)

  def done(self, name: str) -> bool:
    return name in self.data["stages"]

  def record(self, name: str, seconds: float, **info) -> None:
    self.data["stages"][name] = {"seconds": round(seconds, 1), **info}
    self.data["total_s"] = round(sum(s["seconds"] for s in self.data["stages"].values()), 1)
    with open(self.path + ".tmp", "w") as f:
      json.dump(self.data, f, indent=2)
    os.replace(self.path + ".tmp", self.path)
    print(json.dumps({"stage": name, **self.data["stages"][name], "total_s": self.data["total_s"]}),
          file=sys.stderr, flush=True)


def run(config, workdir: str, *, out: str | None) -> dict:
  from data_pipeline import build
  data_dir = str(config.data_dir)
  os.makedirs(workdir, exist_ok=True)
  log = _Log(os.path.join(workdir, "reference.json"))
  schedule = _schedule(config)   # a bad schedule fails before twenty minutes of data building
  dagger_loop.check_schedule([m["name"] for m in config.agent.input.mixture], schedule)
  for b in config.builds:
    name = f"build:{b['dataset']}@{b['scale']}"
    t0 = time.time()
    result = build.build(b["dataset"], float(b["scale"]), data_dir, progress=False)
    if not log.done(name):
      log.record(name, time.time() - t0, instances=result["instances"], path=result["path"])
  if not log.done("dagger"):
    t0 = time.time()
    targets = None if config.eval_targets == "none" else [t for t in config.eval_targets.split(",") if t]
    loop = dagger_loop.iterate_schedule(config.agent, workdir, schedule, data_dir=data_dir,
                                        eval_targets=targets, eval_steps=int(config.eval_steps),
                                        seed=int(config.seed))
    # The loop's own rows time each round (its flights, build and fine-tuning); round 0 is the BC run.
    log.record("dagger", time.time() - t0, final=loop["final"],
               rounds={str(r["round"]): r["seconds"] for r in loop["rounds"]})
  final = log.data["stages"]["dagger"]["final"]
  if out and not log.done("export"):
    from broncho_jax import export
    t0 = time.time()
    export.export_bundle(final, out, overwrite=False)
    log.record("export", time.time() - t0, bundle=out)
  return log.data


def run_from_args(a) -> dict:
  from broncho_jax import configs
  config = configs.apply_overrides(configs.load_config(a.config), a.overrides)
  return run(config, a.workdir, out=a.out or None)
