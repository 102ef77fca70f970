"""`broncho dagger-loop`: DAgger as one command -- rounds of fly -> expert labels -> aggregate -> fine-tune.

  broncho dagger-loop --config experiments/reactive.py:cpu,data_dir=data,corpus=... --workdir runs/ref \
      --rounds 2 --trees 1,2,3,4,5,6 --round-steps 3000 --data-dir data

Round 0 is the config's own training run (`W/round0`, trained here unless it is complete). Round r flies the
agent of round r-1 on the training phantoms (`workflows/dagger.py`: the expert's action executed with
probability beta_r = beta * decay^(r-1), the expert's label recorded at every visited state), builds the
recordings as a user dataset, adds it to the mixture (every earlier round's recordings stay in: DAgger
aggregates; each round's weight defaults to the expert corpus's total weight, so a round's ~20k recorded
states are not drowned by the corpus's own), and fine-tunes from round r-1's weights (`init_from`) with a
fresh schedule of `round_steps`.

The command line's rounds are uniform (the same trees, beta halving); `iterate_schedule` takes one `Round` per
round instead (its trees, beta, steps, flight length, the weight of its recordings, corpora that join, older
entries reweighed): `broncho reference` runs the reference agent's schedule (experiments/reference.py).

Closed-loop figures per round go to `W/dagger.json`: the flights of the collection itself (training trees, the
mixed policy) and, with `--eval-targets`, the round's agent alone on the held-out phantom (seed 1000), greedy,
as `broncho eval` flies it. The loop resumes: a round whose training run is complete and whose row is in
`dagger.json` is skipped; a collection is redone only if its `collect.json` is missing.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import os
import shutil
import sys
import time

from broncho_jax.train import restore


def _complete(run: str, steps: int) -> bool:
  return restore.is_run_dir(run) and (restore.latest_step(run) or 0) >= steps


def _heldout_flights(run: str, targets: list[str], max_steps: int, seed: int) -> dict:
  from broncho_jax.eval import closed_loop, policies
  from broncho_jax.sim import airway_gen
  from data_pipeline import generate
  w = generate.world("human", airway_gen.HELDOUT_PHANTOM_SEED)
  wanted = [t for t in (targets or sorted(w.plans)) if t in w.plans]
  policy, history = policies.greedy_policy(run)
  results = closed_loop.run_trials(w.tree, wanted, policy, history=history, max_steps=max_steps, seed=seed,
                                   env=w.batched_env())
  s = closed_loop.summarize(results)
  return {k: s[k] for k in ("trials", "success", "wrong_branch", "mean_generation", "sd_generation",
                            "mean_actions", "targets", "max_generation")}


def _train(config, run: str) -> None:
  from broncho_jax.train import loop, tasks
  if not _complete(run, int(config.train.steps)):
    loop.train(config, run, tasks.get_task(config.task), progress=False)


def _write_log(log: dict, path: str) -> None:
  with open(path + ".tmp", "w") as f:
    json.dump(log, f, indent=2)
  os.replace(path + ".tmp", path)   # a killed loop never leaves half a log


@dataclasses.dataclass(frozen=True)
class Round:
  """One DAgger round: who flies where, and how its recordings enter the mixture.

  `weight` is the mixture weight of this round's recordings (0: the config mixture's total weight). `add` are
  mixture entries ({name, path, weight}) that join from this round on (e.g. branch-contrast pairs), `reweight`
  new weights for entries already in the mixture, by name (an older round's recordings weighed down as newer
  ones arrive). `seed` seeds the collection (None: the loop's seed + the round number)."""
  trees: tuple[int, ...]
  beta: float
  steps: int
  max_steps: int = 300
  weight: float = 0.0
  add: tuple[dict, ...] = ()
  reweight: tuple[tuple[str, float], ...] = ()
  seed: int | None = None


def check_schedule(names: list[str], schedule: list[Round]) -> None:
  """Every name a round reweighs is in the mixture by then (the config's, earlier rounds' additions and
  recordings dagger1..dagger{r-1}); an added name is new."""
  names = list(names)
  for r, spec in enumerate(schedule, start=1):
    unknown = sorted({n for n, _ in spec.reweight} - set(names))
    if unknown:
      raise ValueError(f"round {r}: reweight names {unknown}, not in the mixture by then ({names})")
    for m in spec.add:
      if m["name"] in names:
        raise ValueError(f"round {r}: adds {m['name']!r}, already in the mixture")
      names.append(m["name"])
    names.append(f"dagger{r}")


def uniform_rounds(rounds: int, trees: list[int], round_steps: int, *, beta: float = 0.5, beta_decay: float = 0.5,
                   max_steps: int = 300, dagger_weight: float = 0.0) -> list[Round]:
  """The command line's schedule: the same trees every round, beta_r = beta * decay^(r-1)."""
  return [Round(tuple(trees), beta * beta_decay ** (r - 1), int(round_steps), int(max_steps), float(dagger_weight))
          for r in range(1, rounds + 1)]


def iterate(config, workdir: str, *, rounds: int, trees: list[int], round_steps: int, data_dir: str,
            beta: float = 0.5, beta_decay: float = 0.5, max_steps: int = 300, dagger_weight: float = 0.0,
            eval_targets: list[str] | None = None, eval_steps: int = 400, seed: int = 0) -> dict:
  schedule = uniform_rounds(rounds, trees, round_steps, beta=beta, beta_decay=beta_decay, max_steps=max_steps,
                            dagger_weight=dagger_weight)
  return iterate_schedule(config, workdir, schedule, data_dir=data_dir, eval_targets=eval_targets,
                          eval_steps=eval_steps, seed=seed)


def iterate_schedule(config, workdir: str, schedule: list[Round], *, data_dir: str,
                     eval_targets: list[str] | None = None, eval_steps: int = 400, seed: int = 0) -> dict:
  """Round 0 (the config's own run), then each round of `schedule` in turn; returns the log (`dagger.json`)."""
  from broncho_jax.workflows import dagger
  from data_pipeline import build
  check_schedule([m["name"] for m in config.input.mixture], schedule)   # before hours of flying and training
  os.makedirs(workdir, exist_ok=True)
  log_path = os.path.join(workdir, "dagger.json")
  log = {"rounds": []}
  if os.path.isfile(log_path):
    with open(log_path) as f:
      log = json.load(f)
  done = {row["round"] for row in log["rounds"]}

  def record(row: dict) -> None:
    log["rounds"] = [r for r in log["rounds"] if r["round"] != row["round"]] + [row]
    _write_log(log, log_path)
    print(json.dumps(row), file=sys.stderr, flush=True)

  t0 = time.time()
  prev = os.path.join(workdir, "round0")
  _train(config, prev)
  if 0 not in done:
    row = {"round": 0, "run": prev, "seconds": round(time.time() - t0, 1)}
    if eval_targets is not None:
      row["heldout"] = _heldout_flights(prev, eval_targets, eval_steps, seed)
    record(row)
  mixture = [dict(m) for m in config.input.mixture]
  auto_weight = sum(float(m.get("weight", 1.0)) for m in mixture) or 1.0   # the whole expert corpus's weight
  for r, spec in enumerate(schedule, start=1):
    t_round = time.time()
    run, episodes = os.path.join(workdir, f"round{r}"), os.path.join(workdir, "episodes", f"round{r}")
    collect_file = os.path.join(episodes, "collect.json")
    if not os.path.isfile(collect_file):
      shutil.rmtree(episodes, ignore_errors=True)   # a killed collection: its partial episodes are redone
      stats = dagger.collect(prev, episodes, list(spec.trees), beta=spec.beta, max_steps=spec.max_steps,
                             seed=seed + r if spec.seed is None else spec.seed)
      with open(collect_file, "w") as f:
        json.dump(stats, f)
    with open(collect_file) as f:
      stats = json.load(f)
    built = build.build_user(episodes, data_dir)
    weights = dict(spec.reweight)
    mixture = [{**m, "weight": float(weights.get(m["name"], m["weight"]))} for m in mixture]
    mixture += [dict(m) for m in spec.add]
    mixture.append({"name": f"dagger{r}", "path": built["path"], "weight": float(spec.weight or auto_weight)})
    cfg = copy.deepcopy(config)
    cfg.input.mixture = [dict(m) for m in mixture]
    cfg.init_from = prev
    cfg.train.steps = int(spec.steps)
    cfg.opt.warmup_steps = min(int(cfg.opt.warmup_steps), max(1, int(spec.steps) // 10))
    _train(cfg, run)
    if r not in done:
      row = {"round": r, "run": run, "beta": stats["beta"], "collect": stats,
             "instances_added": built["instances"], "seconds": round(time.time() - t_round, 1)}
      if eval_targets is not None:
        row["heldout"] = _heldout_flights(run, eval_targets, eval_steps, seed)
      record(row)
    prev = run
  log["final"] = prev
  _write_log(log, log_path)
  return log


def run_from_args(a) -> dict:
  from broncho_jax import configs
  config = configs.apply_overrides(configs.load_config(a.config), a.overrides)
  trees = [int(s) for s in a.trees.split(",") if s.strip()]
  targets = None if a.eval_targets == "none" else [t for t in a.eval_targets.split(",") if t.strip()]
  return iterate(config, a.workdir, rounds=a.rounds, trees=trees, round_steps=a.round_steps,
                 data_dir=a.data_dir, beta=a.beta, beta_decay=a.beta_decay, max_steps=a.max_steps,
                 dagger_weight=a.dagger_weight, eval_targets=targets, eval_steps=a.eval_steps, seed=a.seed)
