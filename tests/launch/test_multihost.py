"""launch/local.sh runs a real two-process jax.distributed training job that agrees with one process.

tests/train/test_core.py already proves the trainer's multi-controller path with hand-set environment
variables; this test drives a training script through the launcher a user runs, so the launcher's coordinator
address, process count and ids are what make the two processes one job. The run is the toy config with its
periodic evals and checkpoints on: a multi-host job meets its first eval and first save long before its last
step, and a test with both off would pass a trainer that crashes there.
"""
import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Every process prints its job's size: two processes that failed to connect would each train alone (on the
# whole data, to the same parameters) and pass unnoticed. Process 0 dumps parameters and metric rows.
SCRIPT = r"""
import json, os, sys
sys.path.insert(0, os.getcwd())
import jax, numpy as np
from broncho_jax.train import distributed, loop, metrics
from tests.train.toy_task import ToyTask, toy_config
distributed.maybe_initialize()
print(f"process {jax.process_index()} process_count {jax.process_count()}", flush=True)
# No dropout: each host reads its own shard, so rows sit in another order in the global batch and would
# draw other dropout masks; everything else (BatchNorm over the global batch, the mean loss) must agree.
cfg = toy_config(6); cfg.train.tensorboard = False; cfg.model.dropout = 0.0   # eval and checkpoint every 3
res = loop.train(cfg, sys.argv[1], ToyTask(), progress=False)
if jax.process_index() == 0:
  rows = [{k: v for k, v in r.items() if k not in ("time", "train/samples_per_s")}
          for r in metrics.read_metrics(sys.argv[1])]
  for r in rows:
    if "eval/toy/accuracy" in r:
      print(f"process_count {jax.process_count()} periodic eval step {r['step']}: "
            f"accuracy {r['eval/toy/accuracy']:.4f} loss {r['eval/toy/loss']:.6f} n {r['eval/toy/n']}", flush=True)
  leaves = [np.asarray(x).tolist() for x in jax.tree.leaves(jax.device_get(res["state"].params))]
  # Listed, not opened: an orbax manager made in one process waits for the other at its barriers.
  steps = sorted(int(d) for d in os.listdir(os.path.join(sys.argv[1], "checkpoints")) if d.isdigit())
  json.dump({"params": leaves, "rows": rows, "checkpoints": list(steps)}, open(sys.argv[2], "w"))
"""


def test_local_sh_two_processes_train_eval_and_checkpoint_like_one(tmp_path):
  script = tmp_path / "run.py"
  script.write_text(SCRIPT)
  env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") and k != "XLA_FLAGS"}
  env.update(JAX_PLATFORMS="cpu", LOG_DIR=str(tmp_path / "logs"))
  two = subprocess.Popen(["bash", "launch/local.sh", "2", sys.executable, str(script), str(tmp_path / "multi"),
                          str(tmp_path / "m.json")], cwd=ROOT, env=env)
  one = subprocess.run([sys.executable, str(script), str(tmp_path / "single"), str(tmp_path / "s.json")], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=300)
  assert one.returncode == 0, one.stderr[-2000:]
  assert "process 0 process_count 1" in one.stdout
  rc = two.wait(timeout=300)
  logs = {p: open(tmp_path / "logs" / p).read() for p in sorted(os.listdir(tmp_path / "logs"))}
  assert rc == 0, f"two-process run failed: { {p: t[-2000:] for p, t in logs.items()} }"
  # The two-process run really was one job of two processes over the global batch.
  for i in range(2):
    assert f"process {i} process_count 2" in logs[f"process_{i}.log"], logs[f"process_{i}.log"][-1000:]
  assert "process_count 2 periodic eval step 3" in logs["process_0.log"]
  multi, single = json.load(open(tmp_path / "m.json")), json.load(open(tmp_path / "s.json"))
  assert multi["checkpoints"] == single["checkpoints"] == [3, 6]
  assert len(multi["params"]) == len(single["params"]) > 0
  for a, b in zip(multi["params"], single["params"]):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-6)
  # Every logged row (train and eval, at the same steps) agrees; evals at steps 3 and 6 cover the whole set.
  assert [sorted(r) for r in multi["rows"]] == [sorted(r) for r in single["rows"]]
  assert [r["step"] for r in multi["rows"] if "eval/toy/loss" in r] == [3, 6]
  for a, b in zip(multi["rows"], single["rows"]):
    for k in a:
      np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-5, err_msg=k)
  assert all(r["eval/toy/n"] == 48 for r in multi["rows"] if "eval/toy/n" in r)
