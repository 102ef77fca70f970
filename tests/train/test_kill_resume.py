"""A real `broncho train` process killed with SIGKILL (between steps, and while an async save is in flight)
resumes to exactly the run that was never interrupted, and its metrics.jsonl holds each step once.

tests/train/test_core.py stops a run gracefully (`stop_after`): nothing is cut short there. Here the process
gets no chance to flush, close or finish a checkpoint; what survives on disk is all the resumed process has.
"""
import json
import logging
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from broncho_jax.train import metrics, restore

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# The toy task (tests/train/toy_task.py: grain iterator over in-memory data, dropout, BatchNorm) as an
# experiment file: 12 steps, a checkpoint every 3 (async), an eval every 3, a metrics row every step.
EXPERIMENT = '''
from tests.train.toy_task import toy_config


def get_config(arg=None):
  c = toy_config(12)
  c.task = "tests.train.toy_task:ToyTask"
  c.train.log_every, c.train.keep, c.train.tensorboard = 1, 4, False
  return c
'''

# `broncho train` whose async commit of one step's checkpoint never finishes: the background thread marks
# the moment (the step's files written or being written, not committed) and waits there to be killed.
HOLD_SAVE = r'''
import os, sys, time
sys.path.insert(0, os.getcwd())
import orbax.checkpoint as ocp
from broncho_jax import cli
hold, marker = int(os.environ["HOLD_SAVE_STEP"]), os.environ["HOLD_MARKER"]
finalize = ocp.CheckpointManager._finalize

def held(self, step, *args, **kwargs):
  if int(step) == hold:
    open(marker, "w").close()
    time.sleep(600)
  return finalize(self, step, *args, **kwargs)

ocp.CheckpointManager._finalize = held
sys.exit(cli.main(sys.argv[1:]))
'''


def _trainer(tmp_path, workdir, entry=("-m", "broncho_jax.cli"), **env) -> subprocess.Popen:
  cmd = [sys.executable, *entry, "train", "--config", str(tmp_path / "toy_exp.py"), "--workdir", str(workdir),
         "--no-progress"]
  full_env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT, BRONCHO_TASK_MODULES="tests.train.toy_task", **env)
  full_env.pop("XLA_FLAGS", None)
  log = open(f"{workdir}.log", "ab")
  return subprocess.Popen(cmd, cwd=ROOT, env=full_env, stdout=log, stderr=subprocess.STDOUT)


def _finish(proc: subprocess.Popen, workdir) -> None:
  assert proc.wait(timeout=300) == 0, open(f"{workdir}.log").read()[-3000:]


def _wait_until(cond, proc: subprocess.Popen, workdir, timeout: float = 300) -> None:
  t0 = time.time()
  while not cond():
    assert proc.poll() is None, f"the trainer ended before the kill point: {open(f'{workdir}.log').read()[-3000:]}"
    assert time.time() - t0 < timeout, "the kill point never came"
    time.sleep(0.02)


def _kill(proc: subprocess.Popen) -> None:
  proc.send_signal(signal.SIGKILL)
  assert proc.wait(timeout=60) == -signal.SIGKILL


def _logged_steps(workdir) -> list[int]:
  return [r["step"] for r in metrics.read_metrics(str(workdir)) if "train/loss" in r]


def _rows(workdir) -> list[dict]:
  return [{k: v for k, v in r.items() if k not in ("time", "train/samples_per_s")}
          for r in metrics.read_metrics(str(workdir))]


def _leaves(workdir) -> list[np.ndarray]:
  """Every leaf of the final train state (step, params, optimizer state, batch stats, RNG counters)."""
  _, _, _, state = restore.restore(str(workdir))
  return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
          for x in jax.tree.leaves(state)]


def _iterator_state(workdir, step: int = 12) -> dict:
  data = os.path.join(workdir, "checkpoints", str(step), "data")
  return {name: open(os.path.join(data, name), "rb").read() for name in sorted(os.listdir(data))
          if name.startswith("process_")}


def _assert_same_run(workdir, reference) -> None:
  ref, got = _leaves(reference), _leaves(workdir)
  assert len(ref) == len(got) > 10
  for a, b in zip(ref, got):
    np.testing.assert_array_equal(a, b)
  assert _iterator_state(workdir) == _iterator_state(reference) != {}
  rows = _rows(workdir)
  assert rows == _rows(reference)
  for key in {k for r in rows for k in r if k != "step"}:   # each step once, train and eval rows alike
    steps = [r["step"] for r in rows if key in r]
    assert steps == sorted(set(steps)), key


def test_sigkill_mid_run_and_mid_async_save_resume_bit_exact(tmp_path, monkeypatch):
  monkeypatch.setenv("BRONCHO_TASK_MODULES", "tests.train.toy_task")   # this process restores the runs too
  (tmp_path / "toy_exp.py").write_text(EXPERIMENT)
  (tmp_path / "hold_save.py").write_text(HOLD_SAVE)
  straight, between, saving = tmp_path / "straight", tmp_path / "between", tmp_path / "saving"
  marker = tmp_path / "holding"
  ref = _trainer(tmp_path, straight)
  # Killed between steps: after the step-6 checkpoint committed and step 7 was logged (a slow reader keeps
  # the run in steps 7..12 long enough to be caught there).
  mid = _trainer(tmp_path, between, BRONCHO_TOY_BATCH_DELAY="0.5")
  # Killed while the step-9 save is in flight: its files are not committed, the resumed run starts from 6.
  held = _trainer(tmp_path, saving, entry=(str(tmp_path / "hold_save.py"),), HOLD_SAVE_STEP="9",
                  HOLD_MARKER=str(marker))
  _wait_until(lambda: os.path.isdir(between / "checkpoints" / "6") and max(_logged_steps(between), default=0) >= 7,
              mid, between)
  _kill(mid)
  assert max(_logged_steps(between)) >= 7
  with open(between / "metrics.jsonl", "a") as f:
    f.write('{"step": 8, "train/lo')   # and a row the kill cut short
  _wait_until(marker.exists, held, saving)
  _kill(held)
  entries = os.listdir(saving / "checkpoints")
  # Killed inside the manager's finalize of step 9: orbax's commit thread may or may not have renamed the step's
  # directory by then (a race inside orbax), so the resumed run starts from 6 or from 9; both must be exact.
  assert any(e.startswith("9") for e in entries), entries
  assert restore.latest_step(str(saving)) in (6, 9) and max(_logged_steps(saving)) > 6
  resumed = [(_trainer(tmp_path, w), w) for w in (between, saving)]
  for proc, workdir in [(ref, straight), *resumed]:
    _finish(proc, workdir)
  _assert_same_run(between, straight)
  _assert_same_run(saving, straight)


def test_metrics_reader_skips_a_truncated_last_line_and_a_resumed_writer_drops_lost_steps(tmp_path, caplog):
  path = tmp_path / "metrics.jsonl"
  rows = [{"step": s, "time": 0.0, "train/loss": 1.0 / s} for s in (1, 2, 3, 4)]
  path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"step": 5, "train/lo')
  with caplog.at_level(logging.WARNING):
    assert metrics.read_metrics(str(tmp_path)) == rows
  assert "truncated last line" in caplog.text
  # The run resumes from its step-2 checkpoint: steps 3 and 4 (and the cut line) are of a lost timeline.
  writer = metrics.MetricWriter(str(tmp_path), tensorboard=False, start_step=2)
  writer.write(3, {"train/loss": 0.5})
  writer.close()
  got = metrics.read_metrics(str(tmp_path))
  assert [r["step"] for r in got] == [1, 2, 3] and got[-1]["train/loss"] == 0.5
  path.write_text(json.dumps(rows[0]) + "\n{broken\n" + json.dumps(rows[1]) + "\n")
  with pytest.raises(ValueError, match=r"metrics.jsonl:2"):
    metrics.read_metrics(str(tmp_path))


def test_a_task_outside_the_registry_loads_only_from_a_listed_module(monkeypatch):
  from broncho_jax.train import tasks
  monkeypatch.delenv(tasks.EXTRA_TASK_MODULES_ENV, raising=False)
  with pytest.raises(ValueError, match="BRONCHO_TASK_MODULES"):
    tasks.get_task("tests.train.toy_task:ToyTask")      # a run's config.json cannot import what it names
  monkeypatch.setenv(tasks.EXTRA_TASK_MODULES_ENV, "tests.train.toy_task")
  assert type(tasks.get_task("tests.train.toy_task:ToyTask")).__name__ == "ToyTask"
