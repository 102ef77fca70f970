"""Sweeps: an experiment's `sweep()` expanded into runs, launched on a backend, and collected into one table.

  broncho sweep --config experiments/reactive.py:tiny --base runs/sweep --backend local --dry-run
  broncho sweep --config experiments/reactive.py:paper --backend slurm     # writes + prints sbatch
  broncho sweep --collect --base runs/sweep                                # results.json / results.md

Each run is `broncho train --config <spec> --workdir <dir> --config.k=v ...` (`broncho eval ...` for a
closed-loop experiment, on every backend) with its own work directory base/<experiment>/<hash>, the hash of
its sorted overrides: re-expanding the same sweep finds the same directories, so a re-launched sweep resumes
every run from its checkpoint instead of starting over. Overrides
are applied to the config at expansion time, so a typo fails before a hundred jobs are queued.
Backends: local (sequential, or N processes at once), SLURM (an array job from launch/slurm/train.sbatch),
Kubernetes (one JobSet per run from launch/k8s/jobset.yaml). Expanding and launching needs the standard
library and ml_collections (the configs) only: no training library is imported.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import inspect
import json
import os
import re
import shlex
import string
import subprocess
import sys
import time
from typing import Any, Sequence

from broncho_jax.configs import project_path

SBATCH_TEMPLATE = project_path("launch", "slurm", "train.sbatch")
JOBSET_TEMPLATE = project_path("launch", "k8s", "jobset.yaml")
MANIFEST = "manifest.json"


@dataclasses.dataclass(frozen=True)
class Run:
  index: int
  name: str                  # short hash of the sorted overrides
  overrides: dict[str, Any]
  workdir: str
  config: str                # the config spec, path[:arg]
  command: str = "train"     # the broncho subcommand: train, or eval for a closed-loop experiment config

  def train_args(self) -> list[str]:
    """Arguments after `broncho <command>`."""
    return ["--config", self.config, "--workdir", self.workdir, "--no-progress"] + [
        f"--config.{k}={_override_text(v)}" for k, v in sorted(self.overrides.items())]


def _override_text(value: Any) -> str:
  # configs.parse_value reads JSON when it parses, else the raw string: bare words stay readable ('early'),
  # anything JSON would misread (e.g. the string "3") or that is not a string goes in as JSON.
  if isinstance(value, str):
    try:
      json.loads(value)
    except json.JSONDecodeError:
      return value
  return json.dumps(value)


def override_hash(overrides: dict[str, Any], length: int = 10) -> str:
  text = json.dumps(overrides, sort_keys=True, separators=(",", ":"), default=str)
  return hashlib.sha256(text.encode()).hexdigest()[:length]


def experiment_name(config_path: str, arg: str | None) -> str:
  """File stem, plus the config argument when there is one (reactive-tiny): variants never share a directory."""
  stem = os.path.splitext(os.path.basename(config_path))[0]
  return stem if not arg else f"{stem}-{re.sub(r'[^A-Za-z0-9._=-]+', '-', arg).strip('-')}"


def _call_sweep(module, fn_name: str, arg: str | None):
  fn = getattr(module, fn_name, None)
  if fn is None:
    raise ValueError(f"{module.__file__} has no {fn_name}() function to expand")
  params = inspect.signature(fn).parameters.values()
  takes_arg = any(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params)
  return fn(arg) if takes_arg else fn()


def expand(config_path: str, arg: str | None = None, *, base: str = "runs/sweep", sweep_fn_name: str = "sweep",
           validate: bool = True) -> list[Run]:
  """The runs of `config_path`'s sweep function: one per override dict, workdir base/<experiment>/<hash>.
  `config_path` may carry the argument itself ('experiments/reactive.py:tiny')."""
  from broncho_jax import configs
  if arg is None and ":" in config_path:
    config_path, arg = configs.split_spec(config_path)
  module = configs.load_module(config_path)
  sweep = _call_sweep(module, sweep_fn_name, arg)
  if not isinstance(sweep, (list, tuple)) or not all(isinstance(o, dict) for o in sweep):
    raise ValueError(f"{config_path}:{sweep_fn_name}() must return a list of override dicts, got {sweep!r}")
  if not sweep:
    raise ValueError(f"{config_path}:{sweep_fn_name}() returned no runs")
  spec = config_path if arg is None else f"{config_path}:{arg}"
  # A closed-loop experiment (world + methods) runs with `broncho eval`; anything else trains.
  base_cfg = module.get_config(arg) if arg is not None else module.get_config()
  command = "eval" if ("world" in base_cfg and "methods" in base_cfg) else "train"
  exp_dir = os.path.join(base, experiment_name(config_path, arg))
  runs, seen = [], {}
  for i, overrides in enumerate(sweep):
    if not all(isinstance(k, str) and k for k in overrides):
      raise ValueError(f"run {i}: override keys must be dotted config paths, got {list(overrides)}")
    name = override_hash(overrides)
    if name in seen:
      raise ValueError(f"runs {seen[name]} and {i} have the same overrides {overrides}: they would share a workdir")
    seen[name] = i
    runs.append(Run(i, name, dict(overrides), os.path.join(exp_dir, name), spec, command))
  if validate:
    config = module.get_config(arg) if arg is not None else module.get_config()
    for r in runs:
      try:
        configs.apply_overrides(copy.deepcopy(config), [f"{k}={_override_text(v)}" for k, v in r.overrides.items()])
      except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"run {r.index} ({r.overrides}): {e}") from e
  return runs


def experiment_dir(runs: Sequence[Run]) -> str:
  if not runs:
    raise ValueError("no runs")
  return os.path.dirname(runs[0].workdir)


def write_manifest(runs: Sequence[Run], backend: str = "local") -> str:
  """base/<experiment>/manifest.json: every run with its overrides, workdir and command (what collect reads)."""
  path = os.path.join(experiment_dir(runs), MANIFEST)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  entries = [{**dataclasses.asdict(r), "command": shlex.join(["broncho", r.command, *r.train_args()])} for r in runs]
  with open(path, "w") as f:
    json.dump({"experiment": os.path.basename(experiment_dir(runs)), "config": runs[0].config, "backend": backend,
               "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "runs": entries}, f, indent=2)
  return path


# ----------------------------------------------------------------------------------------------------------
# Backends


def _default_command() -> list[str]:
  return [sys.executable, "-m", "broncho_jax.cli"]


def run_local(runs: Sequence[Run], processes: int = 1, command: Sequence[str] | None = None,
              gpus_per_run: int = 0, env: dict[str, str] | None = None) -> list[dict[str, Any]]:
  """Runs every run here, `processes` at a time; each logs to workdir/train.log and leaves workdir/status.json.
  With gpus_per_run > 0, slot s sees only GPUs s*k .. s*k+k-1 (else every run would claim every GPU)."""
  if processes < 1:
    raise ValueError(f"processes must be >= 1, got {processes}")
  command = list(command or _default_command())
  pending, running, results = list(runs), {}, []
  free_slots = list(range(processes))
  while pending or running:
    while pending and free_slots:
      run, slot = pending.pop(0), free_slots.pop(0)
      os.makedirs(run.workdir, exist_ok=True)
      run_env = dict(os.environ, **(env or {}))
      if gpus_per_run > 0:
        run_env["CUDA_VISIBLE_DEVICES"] = ",".join(str(slot * gpus_per_run + g) for g in range(gpus_per_run))
      log = open(os.path.join(run.workdir, "train.log"), "ab")
      proc = subprocess.Popen([*command, run.command, *run.train_args()], stdout=log, stderr=subprocess.STDOUT,
                              env=run_env)
      running[proc] = (run, slot, log, time.time())
    time.sleep(0.05)
    for proc in [p for p in running if p.poll() is not None]:
      run, slot, log, t0 = running.pop(proc)
      log.close()
      free_slots.append(slot)
      status = {"name": run.name, "returncode": proc.returncode, "seconds": round(time.time() - t0, 2)}
      with open(os.path.join(run.workdir, "status.json"), "w") as f:
        json.dump(status, f)
      results.append(status)
  return sorted(results, key=lambda s: [r.name for r in runs].index(s["name"]))


def write_slurm(runs: Sequence[Run], template: str = SBATCH_TEMPLATE, root: str | None = None) -> tuple[str, str]:
  """An array job: sweep_args.txt (one run's subcommand and arguments per line, shell-quoted) and sweep.sbatch
  (the template with --array and the args file filled in). Returns (script path, the sbatch command to run)."""
  exp = experiment_dir(runs)
  os.makedirs(os.path.join(exp, "logs"), exist_ok=True)
  args_file = os.path.abspath(os.path.join(exp, "sweep_args.txt"))
  with open(args_file, "w") as f:
    # The subcommand leads each line: the template runs what the line names (`eval` for a closed-loop
    # experiment), never a hard-coded `train`.
    f.writelines(shlex.join([r.command, *r.train_args()]) + "\n" for r in runs)
  lines = open(template).read().splitlines()
  directives = [i for i, line in enumerate(lines) if line.startswith("#SBATCH")]
  if not directives:
    raise ValueError(f"{template} has no #SBATCH directives")
  logs = os.path.abspath(os.path.join(exp, "logs"))
  name = os.path.basename(exp)
  # sbatch reads directives only up to the first command, so ours replace or join the template's block.
  lines = [line for line in lines if not re.match(r"#SBATCH\s+--(output|error|job-name|array)\b", line)]
  last = max(i for i, line in enumerate(lines) if line.startswith("#SBATCH"))
  lines[last + 1:last + 1] = [
      f"#SBATCH --job-name={name}", f"#SBATCH --array=0-{len(runs) - 1}", f"#SBATCH --output={logs}/%A_%a.out",
      f"export SWEEP_ARGS_FILE=\"${{SWEEP_ARGS_FILE:-{args_file}}}\"",
      f"export BRONCHO_ROOT=\"${{BRONCHO_ROOT:-{os.path.abspath(root or os.getcwd())}}}\""]
  script = os.path.join(exp, "sweep.sbatch")
  with open(script, "w") as f:
    f.write("\n".join(lines) + "\n")
  os.chmod(script, 0o755)
  return script, f"sbatch {shlex.quote(script)}"


def k8s_name(run: Run) -> str:
  """A DNS-1035 label short enough for JobSet's pod hostnames (<name>-workers-0-0 <= 63 characters)."""
  exp = re.sub(r"[^a-z0-9-]+", "-", os.path.basename(os.path.dirname(run.workdir)).lower()).strip("-")
  return f"broncho-{exp[:28].strip('-')}-{run.name[:8]}"


def render_jobset(run: Run, image: str, num_processes: int = 1, gpus_per_pod: int = 0, pvc: str = "broncho-runs",
                  data_pvc: str = "broncho-data", template: str = JOBSET_TEMPLATE) -> str:
  if num_processes < 1:
    raise ValueError(f"num_processes must be >= 1, got {num_processes}")
  fields = {"JOB_NAME": k8s_name(run), "IMAGE": image, "NUM_PROCESSES": str(int(num_processes)),
            "GPUS_PER_POD": str(int(gpus_per_pod)), "PVC": pvc, "DATA_PVC": data_pvc,
            "TRAIN_ARGS": json.dumps([run.command, *run.train_args()])}
  return string.Template(open(template).read()).substitute(fields)


def write_k8s(runs: Sequence[Run], image: str, **kwargs) -> tuple[list[str], str]:
  """One rendered JobSet per run under base/<experiment>/k8s/; returns (paths, the kubectl command)."""
  out_dir = os.path.join(experiment_dir(runs), "k8s")
  os.makedirs(out_dir, exist_ok=True)
  paths = []
  for r in runs:
    paths.append(os.path.join(out_dir, f"{k8s_name(r)}.yaml"))
    with open(paths[-1], "w") as f:
      f.write(render_jobset(r, image, **kwargs))
  return paths, f"kubectl apply -f {shlex.quote(out_dir)}"


# ----------------------------------------------------------------------------------------------------------
# Collect


def last_metrics(workdir: str) -> dict[str, Any]:
  """Last logged value of every metric in workdir/metrics.jsonl (a truncated final line is skipped)."""
  out: dict[str, Any] = {}
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return out
  with open(path) as f:
    for line in f:
      try:
        row = json.loads(line)
      except json.JSONDecodeError:
        continue   # a job killed mid-write
      out.update({k: v for k, v in row.items() if k != "time"})
  return out


def collect(base: str, write: bool = True) -> list[dict[str, Any]]:
  """One row per run of every manifest under `base`: overrides (config.<key>), status, last metrics.
  Writes base/results.json and base/results.md."""
  rows = []
  for root, _, files in sorted(os.walk(base)):
    if MANIFEST not in files:
      continue
    manifest = json.load(open(os.path.join(root, MANIFEST)))
    for entry in manifest["runs"]:
      wd = os.path.join(root, entry["name"])   # the manifest sits beside its runs, wherever base was moved
      status_path = os.path.join(wd, "status.json")
      status = json.load(open(status_path)).get("returncode") if os.path.exists(status_path) else None
      row = {"experiment": manifest["experiment"], "name": entry["name"], "workdir": wd, "returncode": status,
             **{f"config.{k}": v for k, v in sorted(entry["overrides"].items())}, **last_metrics(wd)}
      rows.append(row)
  if write:
    os.makedirs(base, exist_ok=True)
    with open(os.path.join(base, "results.json"), "w") as f:
      json.dump(rows, f, indent=2)
    with open(os.path.join(base, "results.md"), "w") as f:
      f.write(results_markdown(rows))
  return rows


def results_markdown(rows: Sequence[dict[str, Any]]) -> str:
  from broncho_jax.eval.stats import markdown_table
  ident = ["experiment", "name", "returncode"]
  keys = [k for k in dict.fromkeys(k for r in rows for k in r) if k not in ident + ["workdir"]]
  keys = sorted(keys, key=lambda k: (not k.startswith("config."), k != "step", k))

  def fmt(v):
    return "" if v is None else (f"{v:.4g}" if isinstance(v, float) else v)
  return markdown_table(ident + keys, [[fmt(r.get(k)) for k in ident + keys] for r in rows])


# ----------------------------------------------------------------------------------------------------------
# Command line (`broncho sweep ...`; `broncho sweep` adds the same arguments)


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--config", help="experiments/FILE.py[:arg] whose sweep() lists the overrides")
  p.add_argument("--base", default="runs/sweep", help="root of the run directories: BASE/<experiment>/<hash>")
  p.add_argument("--backend", choices=("local", "slurm", "k8s"), default="local")
  p.add_argument("--processes", type=int, default=1, help="local: runs at once")
  p.add_argument("--gpus-per-run", type=int, default=0, help="local: GPUs each concurrent run gets")
  p.add_argument("--runs", default=None, help="only these run indices, e.g. 0,2")
  p.add_argument("--sweep-fn", default="sweep", help="name of the function in the config file")
  p.add_argument("--dry-run", action="store_true", help="print the runs and commands, write nothing")
  p.add_argument("--collect", action="store_true", help="merge every run's metrics under --base into a table")
  p.add_argument("--image", default="broncho-jax:latest", help="k8s: container image")
  p.add_argument("--num-processes", type=int, default=1, help="k8s: pods (JAX processes) per run")
  p.add_argument("--gpus-per-pod", type=int, default=0, help="k8s: nvidia.com/gpu limit per pod")
  p.add_argument("--pvc", default="broncho-runs", help="k8s: claim mounted at /workspace/runs")
  p.add_argument("--data-pvc", default="broncho-data", help="k8s: claim mounted at /workspace/data")


def run_from_args(args) -> dict[str, Any]:
  if args.collect:
    rows = collect(args.base)
    return {"runs": len(rows), "results": os.path.join(args.base, "results.json")}
  if not args.config:
    raise SystemExit("--config is required (or --collect)")
  runs = expand(args.config, base=args.base, sweep_fn_name=args.sweep_fn)
  if args.runs:
    wanted = {int(i) for i in args.runs.split(",")}
    runs = [r for r in runs if r.index in wanted]
  out: dict[str, Any] = {"backend": args.backend, "runs": [
      {"index": r.index, "name": r.name, "workdir": r.workdir, "overrides": r.overrides} for r in runs]}
  if args.dry_run:
    out["commands"] = [shlex.join(["broncho", r.command, *r.train_args()]) for r in runs]
    return out
  out["manifest"] = write_manifest(runs, args.backend)
  if args.backend == "local":
    out["status"] = run_local(runs, processes=args.processes, gpus_per_run=args.gpus_per_run)
  elif args.backend == "slurm":
    out["script"], out["submit"] = write_slurm(runs)
  else:
    out["jobsets"], out["submit"] = write_k8s(runs, args.image, num_processes=args.num_processes,
                                              gpus_per_pod=args.gpus_per_pod, pvc=args.pvc, data_pvc=args.data_pvc)
  return out
