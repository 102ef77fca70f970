"""A tiny task for testing the shared training core: conv + depthwise conv + BatchNorm + dropout classifier."""
from __future__ import annotations

import os
import time

import grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx

from broncho_jax.train import distributed


class ToyNet(nnx.Module):
  def __init__(self, rngs: nnx.Rngs, channels: int = 4, classes: int = 3, dropout: float = 0.2):
    self.conv = nnx.Conv(2, channels, (3, 3), rngs=rngs)
    # Depthwise conv: the layer whose weight gradients went wrong on a 2-D mesh (DEVELOPERS.md).
    # No bias before BatchNorm: its true gradient is zero, and Adam would amplify float noise in it into
    # full-size steps that differ between equally valid reduction orders (vmapped vs not).
    self.dw = nnx.Conv(channels, channels, (3, 3), feature_group_count=channels, use_bias=False, rngs=rngs)
    self.bn = nnx.BatchNorm(channels, momentum=0.9, rngs=rngs)
    self.drop = nnx.Dropout(dropout, rngs=rngs)
    self.head = nnx.Linear(channels, classes, rngs=rngs)

  def __call__(self, x, train: bool):
    h = jax.nn.relu(self.conv(x))
    h = self.bn(self.dw(h), use_running_average=not train)
    h = self.drop(jnp.mean(jax.nn.relu(h), axis=(1, 2)), deterministic=not train)
    return self.head(h)


def make_data(n: int = 96, seed: int = 0):
  rng = np.random.default_rng(seed)
  y = rng.integers(0, 3, n)
  x = rng.normal(size=(n, 8, 8, 2)).astype(np.float32) + y[:, None, None, None].astype(np.float32)
  return [{"x": x[i], "y": np.int32(y[i])} for i in range(n)]


class ToyTask:
  name = "toy"

  def build_model(self, config, rngs):
    return ToyNet(rngs, channels=config.model.channels, dropout=config.model.get('dropout', 0.2))

  def loss(self, model, batch, rng, train):
    del rng  # dropout draws from the model's own RNG stream, which lives in the train state
    logits = model(batch["x"], train)
    loss = optax.softmax_cross_entropy_with_integer_labels(logits, batch["y"]).mean()
    return loss, {"accuracy": jnp.mean(jnp.argmax(logits, -1) == batch["y"])}

  def eval_outputs(self, model, batch):
    logits = model(batch["x"], False)
    return {"pred": jnp.argmax(logits, -1),
            "loss": optax.softmax_cross_entropy_with_integer_labels(logits, batch["y"])}

  def train_iterator(self, config, local_batch, process_index, process_count):
    ds = grain.MapDataset.source(make_data()).shuffle(seed=config.seed).repeat()
    ds = ds[process_index::process_count].batch(local_batch, drop_remainder=True)
    delay = float(os.environ.get("BRONCHO_TOY_BATCH_DELAY", "0"))
    if delay:   # a slow reader: a trainer process that a test can kill between two steps
      ds = ds.map(lambda batch: (time.sleep(delay), batch)[1])
    return iter(ds)

  def evaluate(self, config, eval_fn):
    # As the real tasks: each process scores a disjoint share of the eval set (its rows come back from
    # eval_fn aligned with its own labels), then the shares are combined into one score of the whole set.
    data = make_data(48, seed=1)[jax.process_index()::jax.process_count()]
    batch = {k: np.stack([d[k] for d in data]) for k in data[0]}
    out = eval_fn(batch)
    correct, loss = distributed.gather_hosts((out["pred"] == batch["y"], out["loss"]))
    return {"eval/toy/accuracy": float(np.mean(correct)), "eval/toy/loss": float(np.mean(loss)),
            "eval/toy/n": int(len(loss))}


def toy_config(steps: int = 6) -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.model = ml_collections.ConfigDict({"channels": 4, "dropout": 0.2})
  c.input = ml_collections.ConfigDict({"batch_size": 8})
  c.opt = ml_collections.ConfigDict({"name": "adamw", "lr": 1e-2, "weight_decay": 1e-4, "warmup_steps": 2,
                                     "schedule": "cosine", "clip_norm": 1.0, "ema_decay": 0.0})
  c.train = ml_collections.ConfigDict({"steps": steps, "log_every": 2, "eval_every": 3, "ckpt_every": 3,
                                       "keep": 2, "tensorboard": True, "async": True})
  c.replicas = ml_collections.ConfigDict({"seeds": [], "lrs": []})
  return c
