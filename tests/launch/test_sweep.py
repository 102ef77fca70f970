"""Sweep expansion, work-directory hashing, the backends' files and the shell launchers."""
import hashlib
import json
import os
import re
import subprocess
import sys
import textwrap

import pytest
import yaml

from broncho_jax import cli, configs
from broncho_jax.workflows import sweep as ls

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCRIPTS = ["launch/local.sh", "launch/slurm/train.sbatch", "launch/tpu_vm.sh"]

EXPERIMENT = '''
import ml_collections

def get_config(arg=None):
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.name = "base"
  c.opt = ml_collections.ConfigDict({"lr": 1e-3, "steps": 10})
  c.model = ml_collections.ConfigDict({"fusion": "early", "widths": [8, 16]})
  return c

def sweep(arg=None):
  return [{"opt.lr": 1e-3, "model.fusion": "early"}, {"opt.lr": 3e-4, "model.fusion": "late"},
          {"name": "a b'c \\"3\\"", "model.widths": [4, 4], "opt.lr": 1e-4}, {"name": "3"}]

def bad_key():
  return [{"opt.lrr": 1.0}]

def twice():
  return [{"seed": 1}, {"seed": 1}]

def with_arg(arg):
  return [{"seed": int(arg)}]
'''


@pytest.fixture()
def experiment(tmp_path):
  path = tmp_path / "toy_exp.py"
  path.write_text(EXPERIMENT)
  return str(path)


def test_expand_workdirs_are_override_hashes(experiment, tmp_path):
  runs = ls.expand(experiment, base=str(tmp_path / "sweep"))
  assert [r.index for r in runs] == [0, 1, 2, 3]
  assert all(r.workdir == str(tmp_path / "sweep" / "toy_exp" / r.name) for r in runs)
  assert len({r.name for r in runs}) == 4 and all(re.fullmatch(r"[0-9a-f]{10}", r.name) for r in runs)
  # Key order does not matter, values do; the hash is stable across processes (a re-launched sweep must find
  # its old directories): sha256 of the compact, key-sorted JSON, not Python's per-process hash().
  assert ls.override_hash({"a": 1, "b": "x"}) == ls.override_hash({"b": "x", "a": 1})
  assert ls.override_hash({"a": 1}) != ls.override_hash({"a": 2})
  assert ls.override_hash({"opt.lr": 0.001, "m": "late"}) == hashlib.sha256(
      b'{"m":"late","opt.lr":0.001}').hexdigest()[:10]
  again = ls.expand(f"{experiment}:v1", base=str(tmp_path / "sweep"))
  assert [r.name for r in again] == [r.name for r in runs]
  assert os.path.basename(os.path.dirname(again[0].workdir)) == "toy_exp-v1"


def test_expand_refuses_bad_sweeps(experiment, tmp_path):
  with pytest.raises(ValueError, match=r"run 0 .*opt.lrr"):
    ls.expand(experiment, base=str(tmp_path), sweep_fn_name="bad_key")
  with pytest.raises(ValueError, match="share a workdir"):
    ls.expand(experiment, base=str(tmp_path), sweep_fn_name="twice")
  with pytest.raises(ValueError, match="no nope"):
    ls.expand(experiment, base=str(tmp_path), sweep_fn_name="nope")
  (run,) = ls.expand(experiment, "7", base=str(tmp_path), sweep_fn_name="with_arg")
  assert run.overrides == {"seed": 7}


def test_train_args_round_trip_through_the_cli_parser(experiment, tmp_path):
  for run in ls.expand(experiment, base=str(tmp_path)):
    args, unknown = cli.build_parser().parse_known_args(["train", *run.train_args()])
    assert args.workdir == run.workdir and args.config == run.config and args.no_progress
    config = configs.apply_overrides(configs.load_config(args.config), unknown)
    for key, value in run.overrides.items():
      node = config
      for part in key.split("."):
        node = node[part]
      assert node == value, key


def test_real_experiment_expands():
  runs = ls.expand("experiments/reactive.py:tiny", base="runs/sweep")
  assert len(runs) == 4
  assert {(r.overrides["model.fusion"], r.overrides["model.mask"]) for r in runs} == {
      (f, m) for f in ("early", "late") for m in ("full", "causal")}
  assert runs[0].workdir.startswith(os.path.join("runs", "sweep", "reactive-tiny", ""))


FAKE_TRAIN = textwrap.dedent('''
  import json, os, sys
  args = sys.argv[1:]
  assert args[0] == "train"
  workdir = args[args.index("--workdir") + 1]
  def value(text):  # as broncho_jax.configs.parse_value
    try:
      return json.loads(text)
    except json.JSONDecodeError:
      return text
  over = {k: value(v) for k, v in (a[len("--config."):].split("=", 1) for a in args if a.startswith("--config."))}
  if over.get("name") == "3":
    sys.exit(3)
  lr = float(over.get("opt.lr", 1e-3))
  with open(os.path.join(workdir, "metrics.jsonl"), "w") as f:
    f.write(json.dumps({"step": 1, "time": 0.0, "train/loss": 2.0}) + "\\n")
    f.write(json.dumps({"step": 2, "time": 1.0, "train/loss": lr * 100}) + "\\n")
    f.write(json.dumps({"step": 2, "time": 1.0, "eval/toy/accuracy": 0.5}) + "\\n")
    f.write('{"step": 3, "trunc')
''')


def test_local_parallel_backend_and_collect(experiment, tmp_path):
  fake = tmp_path / "fake_train.py"
  fake.write_text(FAKE_TRAIN)
  runs = ls.expand(experiment, base=str(tmp_path / "sweep"))
  manifest = ls.write_manifest(runs)
  status = ls.run_local(runs, processes=2, command=[sys.executable, str(fake)])
  assert [s["name"] for s in status] == [r.name for r in runs]
  assert [s["returncode"] for s in status] == [0, 0, 0, 3]
  assert json.load(open(manifest))["runs"][1]["overrides"] == {"opt.lr": 3e-4, "model.fusion": "late"}
  rows = ls.collect(str(tmp_path / "sweep"))
  by_name = {r["name"]: r for r in rows}
  second = by_name[runs[1].name]
  assert second["config.opt.lr"] == 3e-4 and second["step"] == 2 and second["returncode"] == 0
  assert second["train/loss"] == pytest.approx(3e-2) and second["eval/toy/accuracy"] == 0.5
  assert by_name[runs[3].name]["returncode"] == 3 and "train/loss" not in by_name[runs[3].name]
  md = (tmp_path / "sweep" / "results.md").read_text()
  assert md.splitlines()[0].startswith("| experiment | name | returncode | config.")
  assert json.load(open(tmp_path / "sweep" / "results.json")) == rows


def test_slurm_array_script_hands_each_task_its_run(experiment, tmp_path):
  runs = ls.expand(experiment, base=str(tmp_path / "sweep"))
  script, submit = ls.write_slurm(runs, root=str(tmp_path))
  text = open(script).read()
  assert submit == f"sbatch {script}"
  assert "#SBATCH --array=0-3" in text and text.count("#SBATCH --output=") == 1
  subprocess.run(["bash", "-n", script], check=True)
  for run in (runs[2], runs[0]):  # run 2 has spaces and quotes in a value
    env = dict(os.environ, SLURM_ARRAY_TASK_ID=str(run.index), BRONCHO_SRUN="", BRONCHO="printf %s\\n")
    out = subprocess.run(["bash", script], env=env, capture_output=True, text=True, check=True).stdout
    assert out.splitlines() == ["train", *run.train_args()]


def test_jobset_renders_an_indexed_job_with_a_coordinator(experiment, tmp_path):
  raw = yaml.safe_load(open(ls.JOBSET_TEMPLATE))
  assert raw["kind"] == "JobSet"
  run = ls.expand(experiment, base=str(tmp_path))[2]
  paths, submit = ls.write_k8s([run], "reg/broncho:1", num_processes=2, gpus_per_pod=8)
  doc = yaml.safe_load(open(paths[0]))
  name = doc["metadata"]["name"]
  assert re.fullmatch(r"[a-z]([-a-z0-9]*[a-z0-9])?", name) and len(name + "-workers-0-0") <= 63
  assert doc["spec"]["network"]["enableDNSHostnames"] is True
  (job,) = doc["spec"]["replicatedJobs"]
  spec = job["template"]["spec"]
  assert spec["completionMode"] == "Indexed" and spec["completions"] == spec["parallelism"] == 2
  (container,) = spec["template"]["spec"]["containers"]
  assert container["image"] == "reg/broncho:1" and container["args"] == ["train", *run.train_args()]
  env = {e["name"]: e for e in container["env"]}
  subdomain = doc["spec"]["network"]["subdomain"]
  assert env["JAX_COORDINATOR_ADDRESS"]["value"] == f"{name}-{job['name']}-0-0.{subdomain}:8476"
  assert env["JAX_NUM_PROCESSES"]["value"] == "2"
  assert "job-completion-index" in env["JAX_PROCESS_ID"]["valueFrom"]["fieldRef"]["fieldPath"]
  assert container["resources"]["limits"]["nvidia.com/gpu"] == 8
  assert submit.startswith("kubectl apply -f ")


@pytest.mark.parametrize("script", SCRIPTS)
def test_shell_scripts_parse(script):
  subprocess.run(["bash", "-n", os.path.join(ROOT, script)], check=True)


def test_local_sh_sets_each_process_identity_and_stops_on_failure(tmp_path):
  show = "import os; print(os.environ['JAX_PROCESS_ID'], os.environ['JAX_NUM_PROCESSES'], " \
         "os.environ['JAX_COORDINATOR_ADDRESS'])"
  env = dict(os.environ, LOG_DIR=str(tmp_path / "logs"))
  subprocess.run(["bash", "launch/local.sh", "2", sys.executable, "-c", show], cwd=ROOT, check=True, env=env,
                 timeout=60)
  lines = [(tmp_path / "logs" / f"process_{i}.log").read_text().split() for i in range(2)]
  assert [l[:2] for l in lines] == [["0", "2"], ["1", "2"]] and lines[0][2] == lines[1][2]
  assert lines[0][2].startswith("127.0.0.1:")
  # Process 1 fails at once; process 0 would sleep a minute: local.sh must fail and not wait for it.
  crash = "import os, sys, time; sys.exit(4) if os.environ['JAX_PROCESS_ID'] == '1' else time.sleep(60)"
  res = subprocess.run(["bash", "launch/local.sh", "2", sys.executable, "-c", crash], cwd=ROOT, timeout=30,
                       capture_output=True)
  assert res.returncode != 0
  single = subprocess.run(["bash", "launch/local.sh", "1", sys.executable, "-c",
                           "import os; print('JAX_PROCESS_ID' in os.environ)"], cwd=ROOT, check=True,
                          capture_output=True, text=True, env={k: v for k, v in os.environ.items()
                                                                if not k.startswith("JAX_")})
  assert single.stdout.strip() == "False"


def test_tpu_vm_sh_gives_every_worker_its_index():
  env = dict(os.environ, GCLOUD="echo", TPU_NAME="slice", ZONE="z", NUM_WORKERS="4")
  out = subprocess.run(["bash", "launch/tpu_vm.sh", "--config", "experiments/reactive.py:paper", "--workdir",
                        "/mnt/runs/r"], cwd=ROOT, env=env, check=True, capture_output=True, text=True).stdout
  ids = sorted(int(m) for m in re.findall(r"JAX_PROCESS_ID=(\d+)", out))
  assert ids == [0, 1, 2, 3] and out.count("JAX_NUM_PROCESSES=4") == 4


EVAL_EXPERIMENT = '''
import ml_collections

def get_config(arg=None):
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.world = ml_collections.ConfigDict({"trees": [1000]})
  c.methods = [{"name": "expert", "kind": "expert"}]
  return c

def sweep(arg=None):
  return [{"seed": 0}, {"seed": 1}]
'''

# Writes the subcommand and arguments it was called with into the run's work directory.
RECORD_ARGS = textwrap.dedent('''
  import json, os, sys
  args = sys.argv[1:]
  workdir = args[args.index("--workdir") + 1]
  json.dump(args, open(os.path.join(workdir, "argv.json"), "w"))
''')


@pytest.fixture()
def eval_runs(tmp_path):
  path = tmp_path / "closed_loop_toy.py"
  path.write_text(EVAL_EXPERIMENT)
  runs = ls.expand(str(path), base=str(tmp_path / "sweep"))
  assert [r.command for r in runs] == ["eval", "eval"]
  return runs


def test_every_backend_runs_the_subcommand_its_sweep_entry_names(eval_runs, tmp_path):
  """A closed-loop experiment's runs are `broncho eval` on every backend: local, SLURM, Kubernetes."""
  fake = tmp_path / "record.py"
  fake.write_text(RECORD_ARGS)
  status = ls.run_local(eval_runs, command=[sys.executable, str(fake)])
  assert [s["returncode"] for s in status] == [0, 0]
  for run in eval_runs:
    assert json.load(open(os.path.join(run.workdir, "argv.json"))) == ["eval", *run.train_args()]
  script, _ = ls.write_slurm(eval_runs, root=str(tmp_path))
  for run in eval_runs:
    env = dict(os.environ, SLURM_ARRAY_TASK_ID=str(run.index), BRONCHO_SRUN="", BRONCHO="printf %s\\n")
    out = subprocess.run(["bash", script], env=env, capture_output=True, text=True, check=True).stdout
    assert out.splitlines() == ["eval", *run.train_args()]
  paths, _ = ls.write_k8s(eval_runs, "reg/broncho:1")
  for run, path in zip(eval_runs, paths):
    (job,) = yaml.safe_load(open(path))["spec"]["replicatedJobs"]
    (container,) = job["template"]["spec"]["template"]["spec"]["containers"]
    assert container["command"] + container["args"] == ["broncho", "eval", *run.train_args()]


def test_train_sbatch_by_hand_trains_unless_told_otherwise(tmp_path):
  """`sbatch train.sbatch --config ...` trains; `sbatch train.sbatch eval --config ...` evaluates; any other
  subcommand is refused before anything is launched."""
  env = dict(os.environ, BRONCHO_SRUN="", BRONCHO="printf %s\\n", BRONCHO_ROOT=str(tmp_path))
  env.pop("SWEEP_ARGS_FILE", None)
  args = ["--config", "experiments/reactive.py:tiny", "--workdir", "runs/r"]
  sbatch = os.path.join(ROOT, "launch/slurm/train.sbatch")
  for lead, expected in (([], "train"), (["eval"], "eval"), (["train"], "train")):
    out = subprocess.run(["bash", sbatch, *lead, *args], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.splitlines() == [expected, *args]
  bad = subprocess.run(["bash", sbatch, "export", *args], env=env, capture_output=True, text=True)
  assert bad.returncode == 2 and "unknown subcommand 'export'" in bad.stderr and not bad.stdout
