"""Fixtures: a tiny trained-layout run directory (orbax checkpoint, config.json) and its exported bundle.

The run is not trained (tests must stay seconds long): it is the tiny reactive config's initial state with
its parameters perturbed and its BatchNorm statistics calibrated on a batch of frames, saved exactly where
and how the trainer saves, so `export_bundle` goes through the real restore path (`train.restore.load_run`)
and folding has non-trivial statistics to fold.
"""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from broncho_jax import configs, export
from broncho_jax.models.layers import BatchNorm
from broncho_jax.train import checkpoint as ckpt_lib, optim, state as state_lib, tasks


def make_tiny_run(workdir: str, fusion: str = "late", seed: int = 0) -> str:
  cfg = configs.load_config(f"experiments/reactive.py:tiny,fusion={fusion}")
  cfg.opt.total_steps = int(cfg.train.steps)   # as load_run rebuilds it: same optimizer layout
  task = tasks.get_task(cfg.task)
  graphdef, st = state_lib.init_state(task, cfg, optim.make_optimizer(cfg.opt), seed=seed)
  rng = np.random.default_rng(seed + 11)
  # Random weights, then BatchNorm statistics calibrated on a batch of varied frames: at init the running
  # statistics (0, 1) do not match the activations, which shrink layer after layer until the logits barely
  # depend on the input -- an equality test on such a model would prove little.
  params = jax.tree.map(lambda x: jnp.asarray(_jitter(rng, x, 0.3)), st.params)
  model = nnx.merge(graphdef, params, st.model_state)
  model.eval()
  norms = [m for _, m in nnx.iter_modules(model) if isinstance(m, BatchNorm)]
  for bn in norms:
    bn.use_running_average, bn.momentum = False, 0.0     # one pass: running stats = this batch's stats
  obs = varied_frames(8, seed)
  nnx.jit(lambda m, o, g: m(o, g))(model, obs.reshape(4, 2, *obs.shape[1:]), varied_frames(4, seed + 1))
  for bn in norms:
    bn.use_running_average, bn.momentum = True, 0.99
  _, params, rest = nnx.split(model, nnx.Param, ...)
  st = st.replace(params=params, model_state=rest, step=jnp.asarray(int(cfg.train.steps), jnp.int32))
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, "config.json"), "w") as f:
    f.write(cfg.to_json_best_effort(indent=2))
  ckpt = ckpt_lib.Checkpointer(os.path.join(workdir, "checkpoints"), async_save=False)
  ckpt.save(int(cfg.train.steps), st, force=True)
  ckpt.close()
  return workdir


def _jitter(rng, x, scale):   # on the host: one numpy draw per leaf, not an eager jax dispatch
  x = np.asarray(x)
  if not np.issubdtype(x.dtype, np.floating):
    return x
  return (x + scale * rng.standard_normal(x.shape).astype(x.dtype) * (x.std() + 0.05)).astype(x.dtype)


def varied_frames(n, seed=0, shape=(64, 85, 3)):
  """Frames with different brightness, tint and texture scale: they pass the frame checks and move the logits."""
  rng = np.random.default_rng(seed)
  out = []
  for _ in range(n):
    level, tint, noise = rng.uniform(40, 200), rng.uniform(-40, 40, 3), rng.uniform(10, 50)
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    blob = 60 * np.sin(xx / rng.uniform(3, 15) + rng.uniform(0, 6)) * np.cos(yy / rng.uniform(3, 15))
    img = level + tint + blob[..., None] + rng.normal(0, noise, shape)
    out.append(np.clip(img, 0, 255).astype(np.uint8))
  return np.stack(out)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
  return make_tiny_run(str(tmp_path_factory.mktemp("tiny_run")))


@pytest.fixture(scope="session")
def tiny_bundle(tiny_run, tmp_path_factory):
  out = str(tmp_path_factory.mktemp("bundles") / "tiny")
  export.export_bundle(tiny_run, out)
  return out


def read_manifest(bundle_dir):
  with open(os.path.join(bundle_dir, "manifest.json")) as f:
    return json.load(f)


frames = varied_frames


@pytest.fixture(scope="session")
def mem_bundle(tmp_path_factory):
  """A bundle of an in-memory tiny late-fusion model (no checkpoint: cheaper) for tests of the runtime."""
  from broncho_jax.models import reactive
  cfg = configs.load_config("experiments/reactive.py:tiny,fusion=late")
  from tests.model_helpers import calibrate_bn
  model = reactive.ReactiveAgent(reactive.ReactiveConfig.from_dict(cfg.model.to_dict()), rngs=nnx.Rngs(0))
  calibrate_bn(model, np.stack([frames(4, 21), frames(4, 22)], 1), frames(4, 23))   # logits that move with frames
  out = str(tmp_path_factory.mktemp("bundles") / "mem")
  export.export_bundle("", out, model=model, config=cfg)
  return out
