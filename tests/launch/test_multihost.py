"""launch/local.sh runs a real two-process jax.distributed training job that agrees with one process.

tests/train/test_core.py already proves the trainer's multi-controller path with hand-set environment
variables; this test drives the same training script through the launcher a user runs, so the launcher's
coordinator address, process count and ids are what make the two processes one job.
"""
import json
import os
import subprocess
import sys

import numpy as np

from tests.train.test_core import MULTI_SCRIPT

# The trainer script of the core test, plus a line that shows how many processes formed the job: two
# processes that failed to connect would each train alone, write the same parameters, and pass unnoticed.
SCRIPT = MULTI_SCRIPT + "\nprint(f'process_count={jax.process_count()}', flush=True)\n"
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_local_sh_two_processes_train_like_one(tmp_path):
  script = tmp_path / "run.py"
  script.write_text(SCRIPT)
  env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") and k != "XLA_FLAGS"}
  env.update(JAX_PLATFORMS="cpu", LOG_DIR=str(tmp_path / "logs"))
  two = subprocess.Popen(["bash", "launch/local.sh", "2", sys.executable, str(script), str(tmp_path / "multi"),
                          str(tmp_path / "m.json")], cwd=ROOT, env=env)
  one = subprocess.Popen(["bash", "launch/local.sh", "1", sys.executable, str(script), str(tmp_path / "single"),
                          str(tmp_path / "s.json")], cwd=ROOT, env=env)
  assert one.wait(timeout=300) == 0
  if two.wait(timeout=300) != 0:
    logs = {p: open(tmp_path / "logs" / p).read()[-2000:] for p in os.listdir(tmp_path / "logs")}
    raise AssertionError(f"two-process run failed: {logs}")
  # The two-process run really was one job of two processes over the global batch.
  log0 = open(tmp_path / "logs" / "process_0.log").read()
  assert "process_count=2" in log0, log0[-1000:]
  multi, single = json.load(open(tmp_path / "m.json")), json.load(open(tmp_path / "s.json"))
  assert len(multi) == len(single) > 0
  for a, b in zip(multi, single):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-6)
