"""Input per process: in a two-process jax.distributed job each process reads a disjoint shard of every dataset.

Two real processes on 127.0.0.1 (gloo collectives) form one job; the shard each reads comes from the job itself
(`jax.process_index()` / `jax.process_count()`, through the paths the trainer uses), not from numbers the test
hands it. Each process reads one epoch of every input and reports which examples it saw:
- the policy pipeline (reactive / GNM / VAE training input, via `ReactiveTask.train_iterator`) and its padded
  evaluation pipeline (rows marked valid);
- the world model's latent windows (`world_model_input.train_dataset` / `eval_dataset`);
- CycleGAN's unpaired real frames, and the virtual frames each process draws from.
The parent checks that the two processes' examples are disjoint and, together, every example of the split.
"""
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from data_pipeline import sources
from tests.data.test_pipeline import _build, _episode

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
VAL_FRACTION = 0.3
N_REAL, N_VIRTUAL = 13, 9   # odd counts: the two shards differ in length

SCRIPT = r"""
import json, os, sys
sys.path.insert(0, os.getcwd())
import jax, ml_collections, numpy as np
from broncho_jax.train import distributed
assert distributed.maybe_initialize(), "no cluster detected: the job would not be one job"
pid, n = jax.process_index(), jax.process_count()
path, out, val_fraction, n_real, n_virtual = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])

from broncho_jax.configs import inputs
from broncho_jax.train.tasks.reactive import ReactiveTask
from data_pipeline import pipeline, unpaired_input, world_model_input as wmi

def rows(batch, keys=("episode_id", "step_index")):
  keep = batch["valid"] if "valid" in batch else np.ones(len(batch[keys[0]]), bool)
  return [[int(batch[k][i]) for k in keys] for i in np.flatnonzero(keep)]

seen = {}
cfg = ml_collections.ConfigDict({"seed": 0, "input": inputs.policy_input_config(), "model": {"num_actions": 7}})
cfg.input.mixture = [{"name": "main", "path": path, "weight": 1.0}]
cfg.input.update(batch_size=1, num_epochs=1, read_threads=0, workers=0, val_fraction=val_fraction)
cfg.input.augment.enabled = False
# The trainer's call: the task turns (process index, count) into the pipeline's shard.
seen["policy_train"] = [r for b in ReactiveTask().train_iterator(cfg, 1, pid, n) for r in rows(b)]
ev = cfg.input.copy_and_resolve_references()
ev.shard_index = ev.shard_count = None      # unpinned: the pipeline asks the job (pipeline.host_shard)
ev.batch_size = 4
seen["policy_eval"] = [r for b in pipeline.make_pipeline(ev, train=False) for r in rows(b)]

frames = wmi.load_frames(path, split="all", context=1, horizon=2)
latents = np.zeros((len(frames.frames), 2, 2, 1), np.float32)
src = wmi.LatentWindows(latents=latents, latents_mirrored=None, frames=frames)
mine = len(range(pid, len(src), n))
it = iter(wmi.train_dataset([src], [1.0], batch_size=1, seed=0, mirror_p=0.0, shard_index=pid, shard_count=n))
seen["wm_train"] = [r for _ in range(mine) for r in rows(next(it))]
seen["wm_eval"] = [r for b in wmi.eval_dataset([src], batch_size=3, shard_index=pid, shard_count=n) for r in rows(b)]

# Frames whose pixels say which frame they are: real k is all k, virtual k all 100 + k.
real = np.broadcast_to(np.arange(n_real, dtype=np.uint8)[:, None, None, None], (n_real, 64, 85, 3)).copy()
virtual = np.broadcast_to((100 + np.arange(n_virtual, dtype=np.uint8))[:, None, None, None],
                          (n_virtual, 64, 85, 3)).copy()
ucfg = unpaired_input.default_config()
ucfg.update(batch_size=1, flip=False, read_threads=0)
it = iter(unpaired_input.make_pipeline(ucfg, real=real, virtual=virtual, shard_index=pid, shard_count=n))
pairs = [next(it) for _ in range(4 * len(range(pid, n_real, n)))]   # four epochs of this process's real frames
seen["real"] = [[int(p["real"][0, 0, 0, 0])] for p in pairs[:len(range(pid, n_real, n))]]
seen["virtual"] = [[int(p["virtual"][0, 0, 0, 0]) - 100] for p in pairs]
json.dump({"pid": pid, "count": n, "seen": seen}, open(out, "w"))
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  root = tmp_path_factory.mktemp("shards")
  rng = np.random.default_rng(0)
  episodes = [_episode(e, 5 + e % 4, f"traj{e // 2}", "phantom", rng) for e in range(14)]
  return _build(root, "main", episodes)


def _expected(path: str) -> dict[str, set]:
  train = sources.StepSource(path, split="train", history=1, val_fraction=VAL_FRACTION)
  val = sources.StepSource(path, split="val", history=1, val_fraction=VAL_FRACTION)
  windows = sources.WindowSource(path, split="all", context=1, horizon=2)
  ids = lambda src: {(int(src[i]["episode_id"]), int(src[i]["step_index"])) for i in range(len(src))}  # noqa: E731
  return {"policy_train": ids(train), "policy_eval": ids(val), "wm_train": ids(windows), "wm_eval": ids(windows),
          "real": {(k,) for k in range(N_REAL)}}


def test_two_processes_read_disjoint_shards_that_cover_every_dataset(dataset, tmp_path):
  script = tmp_path / "shards.py"
  script.write_text(SCRIPT)
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  base = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") and k != "XLA_FLAGS"}
  base["JAX_PLATFORMS"] = "cpu"
  procs = []
  for pid in range(2):
    env = dict(base, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid))
    procs.append(subprocess.Popen([sys.executable, str(script), dataset, str(tmp_path / f"p{pid}.json"),
                                   str(VAL_FRACTION), str(N_REAL), str(N_VIRTUAL)], cwd=ROOT, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
  for p in procs:
    out, _ = p.communicate(timeout=420)
    assert p.returncode == 0, out[-3000:]
  reports = [json.load(open(tmp_path / f"p{pid}.json")) for pid in range(2)]
  assert sorted((r["pid"], r["count"]) for r in reports) == [(0, 2), (1, 2)]   # one job of two processes
  expected = _expected(dataset)
  for name, want in expected.items():
    a, b = ({tuple(x) for x in r["seen"][name]} for r in reports)
    for r in reports:   # within a process, one epoch shows each example once
      assert len(r["seen"][name]) == len({tuple(x) for x in r["seen"][name]}), (name, r["pid"])
    assert a and b, f"{name}: a process read nothing"
    assert not a & b, f"{name}: both processes read {sorted(a & b)[:5]}"
    assert a | b == want, f"{name}: together they miss {sorted(want - (a | b))[:5]}"
  # Virtual frames are drawn at random, so only disjointness is certain: each process draws from its own shard.
  va, vb = ({x[0] for x in r["seen"]["virtual"]} for r in reports)
  assert va and vb and not va & vb and va | vb <= set(range(N_VIRTUAL))
