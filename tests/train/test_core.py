import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from broncho_jax.train import checkpoint as ckpt_lib, distributed, loop, metrics
from tests.train.toy_task import ToyTask, toy_config


def _plain(tree):
  """Arrays with typed PRNG keys turned into their key data, for comparison."""
  return jax.tree.map(lambda x: np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(
      x.dtype, jax.dtypes.prng_key) else x), tree)


def _params(result):
  return jax.tree.map(np.asarray, jax.device_get(result["state"].params))


def test_train_writes_config_metrics_and_learns(tmp_path):
  res = loop.train(toy_config(12), str(tmp_path), ToyTask(), progress=False)
  assert json.load(open(tmp_path / "config.json"))["train"]["steps"] == 12
  rows = metrics.read_metrics(str(tmp_path))
  losses = [r["train/loss"] for r in rows if "train/loss" in r]
  assert losses[-1] < losses[0]
  assert any("eval/toy/accuracy" in r for r in rows)
  assert os.path.isdir(tmp_path / "tb")
  assert int(res["state"].step) == 12


def test_kill_and_resume_is_bit_exact(tmp_path):
  straight = loop.train(toy_config(6), str(tmp_path / "a"), ToyTask(), progress=False)
  # Pre-empted after 4 steps: the step-3 checkpoint (state + data iterator) is all that survives.
  loop.train(toy_config(6), str(tmp_path / "b"), ToyTask(), progress=False, stop_after=4)
  resumed = loop.train(toy_config(6), str(tmp_path / "b"), ToyTask(), progress=False)
  jax.tree.map(np.testing.assert_array_equal, _params(straight), _params(resumed))
  jax.tree.map(np.testing.assert_array_equal, _plain(straight["state"].model_state),
               _plain(resumed["state"].model_state))
  steps = [r["step"] for r in metrics.read_metrics(str(tmp_path / "b")) if "train/loss" in r]
  assert steps[-1] == 6


def test_the_step_donates_its_state_and_every_async_checkpoint_stays_intact(tmp_path):
  """The jitted step reuses the state's buffers; each async checkpoint still holds its own step's values
  (the loop hands orbax a copy), equal to a run stopped at that step."""
  cfg = toy_config(4)
  _, state, train_step, _, mesh, _ = loop.build(cfg, ToyTask())
  batch = distributed.put_batch(next(ToyTask().train_iterator(cfg, int(cfg.input.batch_size), 0, 1)), mesh)
  leaf = jax.tree.leaves(state.params)[0]
  train_step(state, batch)
  assert leaf.is_deleted()
  cfg.train.ckpt_every, cfg.train.keep = 1, 4
  loop.train(cfg, str(tmp_path / "every"), ToyTask(), progress=False)
  ckpt = ckpt_lib.Checkpointer(str(tmp_path / "every" / "checkpoints"))
  try:
    assert ckpt.manager.all_steps() == [1, 2, 3, 4]
    for k in (1, 2, 3):
      ref = loop.train(toy_config(4), str(tmp_path / f"stop{k}"), ToyTask(), progress=False, stop_after=k)
      restored = ckpt.restore(ckpt_lib.abstract_like(ref["state"]), step=k)
      jax.tree.map(np.testing.assert_array_equal, _params(ref), jax.tree.map(np.asarray, restored.params))
  finally:
    ckpt.close()


def test_vmapped_replicas_equal_separate_runs(tmp_path):
  cfg = toy_config(4)
  cfg.replicas.seeds = [0, 5]
  cfg.replicas.lrs = [1e-2, 3e-3]
  both = loop.train(cfg, str(tmp_path / "r"), ToyTask(), progress=False)
  for i, (seed, lr) in enumerate([(0, 1e-2), (5, 3e-3)]):
    one = toy_config(4)
    one.replicas.seeds, one.replicas.lrs = [seed], [lr]
    single = loop.train(one, str(tmp_path / f"s{i}"), ToyTask(), progress=False)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[i], b, rtol=1e-5, atol=1e-6),
                 _params(both), _params(single))


SHARDED_SCRIPT = r"""
import os, sys, json
sys.path.insert(0, os.getcwd())
import jax, numpy as np
from broncho_jax.train import loop, distributed
from tests.train.toy_task import ToyTask, toy_config
n = int(sys.argv[1])
cfg = toy_config(2); cfg.num_devices = n; cfg.input.batch_size = 16; cfg.opt.ema_decay = 0.0
cfg.train.eval_every = 0
res = loop.train(cfg, sys.argv[2], ToyTask(), progress=False)
leaves = [np.asarray(x).tolist() for x in jax.tree.leaves(jax.device_get(res["state"].params))]
json.dump(leaves, open(sys.argv[3], "w"))
"""


def test_sharded_train_step_equals_single_device(tmp_path):
  """8 fake CPU devices vs 1: same params after two steps (gradients of the depthwise conv included)."""
  script = tmp_path / "run.py"
  script.write_text(SHARDED_SCRIPT)
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
  outs = []
  for n in (1, 8):
    out = tmp_path / f"p{n}.json"
    subprocess.run([sys.executable, str(script), str(n), str(tmp_path / f"w{n}"), str(out)], check=True,
                   env=env, cwd=os.getcwd(), timeout=300)
    outs.append(json.load(open(out)))
  for a, b in zip(*outs):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-6)


MODEL_SCRIPT = r"""
import os, sys, json
sys.path.insert(0, os.getcwd())
import jax, numpy as np
from broncho_jax import configs
from broncho_jax.train import distributed, loop, tasks
name, out = sys.argv[1], sys.argv[2]
if name == "reactive":
  cfg = configs.load_config("experiments/reactive.py:tiny")
else:
  cfg = configs.load_config("experiments/world_model.py:tiny")
  cfg.model.latent_shape = [4, 6, 4]   # no VAE run: the DiT alone, on latents of this shape
cfg.input.batch_size = 8
# Adam's first steps move each weight by about lr * sign(grad): parameters equal up to sign would pass a
# gradient scaled wrong on one mesh. With eps far above |grad| the step is ~lr * grad, so they must agree.
cfg.opt.eps = 1.0
rng = np.random.default_rng(0)
if name == "reactive":
  p = int(cfg.model.context_size) + 1
  def batch():
    action = rng.integers(0, 7, 8).astype(np.int32)
    return {"obs": rng.integers(0, 255, (8, p, 64, 85, 3), dtype=np.uint8),
            "goal": rng.integers(0, 255, (8, 64, 85, 3), dtype=np.uint8), "action": action,
            "acceptable": np.eye(7, dtype=bool)[action] | (rng.random((8, 7)) < 0.3)}
else:
  h = int(cfg.input.horizon)
  def batch():
    return {"latents": rng.standard_normal((8, h + 1, *cfg.model.latent_shape)).astype(np.float32),
            "actions": rng.integers(0, 7, (8, h)).astype(np.int32)}
batches = [batch(), batch()]
res = {}
for n in (1, 8):
  cfg.num_devices = n
  _, state, train_step, _, mesh, _ = loop.build(cfg, tasks.get_task(cfg.task))
  ms = []
  for b in batches:
    state, m = train_step(state, distributed.put_batch(b, mesh))
    ms.append({k: float(v) for k, v in jax.device_get(m).items()})
  res[n] = {"metrics": ms, "params": [np.asarray(x).tolist() for x in jax.tree.leaves(jax.device_get(state.params))],
            "model_state": [np.asarray(x).tolist() for x in jax.tree.leaves(jax.device_get(state.model_state))
                            if not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)]}
json.dump(res, open(out, "w"))
"""


@pytest.mark.parametrize("model", ["reactive", "dit"])
def test_sharded_train_step_of_the_real_models_equals_single_device(tmp_path, model):
  """The tiny reactive agent (EfficientNet with the production depthwise custom_vjp, BatchNorm over the
  batch, the transformer) and the tiny DiT: two whole train steps on 8 fake CPU devices equal one device in
  parameters, model state (batch statistics) and metrics."""
  script = tmp_path / "run.py"
  script.write_text(MODEL_SCRIPT)
  # Both meshes in one process with the same flags; no LLVM optimisation: the compiles dominate this test
  # (the partitioning under test happens before the backend, the same at any optimisation level).
  env = dict(os.environ, JAX_PLATFORMS="cpu",
             XLA_FLAGS="--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=0")
  out = tmp_path / "out.json"
  subprocess.run([sys.executable, str(script), model, str(out)], check=True, env=env, cwd=os.getcwd(), timeout=600)
  res = json.load(open(out))
  one, eight = res["1"], res["8"]
  assert len(one["params"]) == len(eight["params"]) > 10
  for a, b in zip(one["params"] + one["model_state"], eight["params"] + eight["model_state"]):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
  for a, b in zip(one["metrics"], eight["metrics"]):
    assert a.keys() == b.keys()
    for k in a:
      assert a[k] == pytest.approx(b[k], rel=1e-5, abs=1e-6), k


MULTI_SCRIPT = r"""
import os, sys, json
sys.path.insert(0, os.getcwd())
import jax, numpy as np
from broncho_jax.train import loop
from tests.train.toy_task import ToyTask, toy_config
# No dropout: each host reads its own shard, so rows sit in another order in the global batch and would
# draw other dropout masks; everything else (BatchNorm over the global batch, the mean loss) must agree.
cfg = toy_config(3); cfg.train.eval_every = 0; cfg.train.tensorboard = False; cfg.model.dropout = 0.0
res = loop.train(cfg, sys.argv[1], ToyTask(), progress=False)
if jax.process_index() == 0:
  leaves = [np.asarray(x).tolist() for x in jax.tree.leaves(jax.device_get(res["state"].params))]
  json.dump(leaves, open(sys.argv[2], "w"))
"""


def test_two_processes_on_loopback_agree_with_one(tmp_path):
  """jax.distributed with two local processes (gloo) trains the toy config to the same params as one."""
  import socket
  script = tmp_path / "run.py"
  script.write_text(MULTI_SCRIPT)
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  base = dict(os.environ, JAX_PLATFORMS="cpu")
  base.pop("XLA_FLAGS", None)
  procs = []
  for pid in range(2):
    env = dict(base, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid))
    procs.append(subprocess.Popen([sys.executable, str(script), str(tmp_path / "multi"), str(tmp_path / "m.json")],
                                  env=env, cwd=os.getcwd()))
  assert all(p.wait(timeout=300) == 0 for p in procs)
  subprocess.run([sys.executable, str(script), str(tmp_path / "single"), str(tmp_path / "s.json")], env=base,
                 cwd=os.getcwd(), check=True, timeout=300)
  for a, b in zip(json.load(open(tmp_path / "m.json")), json.load(open(tmp_path / "s.json"))):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-6)


def test_init_from_starts_from_a_run_with_a_fresh_optimizer_and_refuses_another_network(tmp_path, monkeypatch):
  monkeypatch.setenv("BRONCHO_TASK_MODULES", "tests.train.toy_task")   # restoring the source reads its task
  src_cfg = toy_config(6)
  src_cfg.task = "tests.train.toy_task:ToyTask"
  src = loop.train(src_cfg, str(tmp_path / "src"), ToyTask(), progress=False)
  cfg = toy_config(3)
  cfg.init_from = str(tmp_path / "src")
  ft = loop.train(cfg, str(tmp_path / "ft"), ToyTask(), progress=False, stop_after=0)   # no step: the start
  jax.tree.map(np.testing.assert_array_equal, _params(src), _params(ft))
  assert int(ft["state"].step) == 0                                   # a fresh schedule
  assert all(float(np.abs(np.asarray(x)).max()) == 0.0                # and fresh Adam moments
             for x in jax.tree.leaves(ft["state"].opt_state) if np.asarray(x).dtype.kind == "f")
  fresh = loop.train(toy_config(3), str(tmp_path / "fresh"), ToyTask(), progress=False, stop_after=0)
  assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(_params(fresh)),
                                                       jax.tree.leaves(_params(src))))
  with pytest.raises(FileNotFoundError, match="not a run directory"):
    bad = toy_config(3)
    bad.init_from = str(tmp_path / "nowhere")
    loop.train(bad, str(tmp_path / "bad"), ToyTask(), progress=False, stop_after=0)
  wider = toy_config(3)
  wider.model.channels = 6
  wider.init_from = str(tmp_path / "src")
  with pytest.raises(ValueError, match="a different network"):
    loop.train(wider, str(tmp_path / "wider"), ToyTask(), progress=False, stop_after=0)
