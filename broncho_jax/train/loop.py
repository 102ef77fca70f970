"""The one train loop: mesh, input, model, shard, update step, checkpoint, evals (big_vision's sections).

`train(config, workdir, task)` writes `config.json`, appends metrics to `metrics.jsonl` (and TensorBoard),
checkpoints state + data-iterator state with orbax, and resumes automatically when the work directory holds
a checkpoint. `config.replicas` trains N replicas (seeds and/or learning rates) in one vmapped, jitted step.
A task supplies the model, the loss, its input iterator and its evaluation (see `state.Task`).
"""
from __future__ import annotations

import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.train import accelerator, checkpoint as ckpt_lib
from broncho_jax.train import distributed, metrics as metrics_lib, optim, restore, state as state_lib


def _replica_specs(config) -> list[tuple[int, float]]:
  """(seed, learning-rate scale) per replica from config.replicas.{seeds, lrs} (JSON lists); default one."""
  rep = config.get("replicas", None)
  seeds = list(rep.get("seeds", []) or []) if rep is not None else []
  lrs = list(rep.get("lrs", []) or []) if rep is not None else []
  n = max(len(seeds), len(lrs), 1)
  seeds = seeds or [int(config.seed) + i for i in range(n)]
  lrs = lrs or [float(config.opt.lr)] * n
  if len(seeds) != len(lrs):
    raise ValueError(f"config.replicas: {len(seeds)} seeds but {len(lrs)} learning rates")
  return [(int(s), float(lr) / float(config.opt.lr)) for s, lr in zip(seeds, lrs)]


def write_config(config, workdir: str) -> None:
  if jax.process_index() == 0:
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "config.json"), "w") as f:
      f.write(config.to_json_best_effort(indent=2) if hasattr(config, "to_json_best_effort")
              else json.dumps(dict(config), indent=2, default=str))


def build(config, task):
  """(graphdef, initial state (stacked if replicas), jitted train step, jitted eval step, mesh, n_replicas)."""
  mesh = distributed.make_mesh(config.get("num_devices", None))
  opt_cfg = config.opt
  opt_cfg.total_steps = int(config.train.steps)
  tx = optim.make_optimizer(opt_cfg)
  specs = _replica_specs(config)
  ema = float(config.opt.get("ema_decay", 0.0)) > 0
  built = [state_lib.init_state(task, config, tx, seed, scale, ema) for seed, scale in specs]
  graphdef = built[0][0]
  states = [s for _, s in built]
  step_fn = state_lib.make_train_step(task, graphdef, tx, float(config.opt.get("ema_decay", 0.0)))
  eval_fn = state_lib.make_eval_step(task, graphdef, use_ema=ema)
  if len(specs) > 1:
    state = state_lib.stack_states(states)
    step_fn = jax.vmap(step_fn, in_axes=(0, None))  # every replica sees the same batches
  else:
    state = states[0]
  rep = distributed.replicated(mesh)
  state = distributed.replicate(state, mesh)
  # The state is donated: its buffers become the next state's (an in-place optimizer update instead of a
  # fresh ~4 x params bytes each step; the paper-size step at batch 32 measured 24.7 -> 27.9 samples/s).
  # Jitted over the state's leaves (state_lib.LeafStep: the Python flattening of nnx Variables was ~10% of a
  # `cpu` reactive step); train() holds the leaves and rebuilds the TrainState for evals and checkpoints.
  train_step = state_lib.LeafStep(step_fn, state, out_shardings=(rep, rep))
  # Eval outputs are per-example rows, sharded like the batch that made them: each process takes back its own
  # rows (distributed.host_rows). Without a declared sharding the output lands wherever XLA puts it, and with
  # several processes most of it on devices this process cannot read.
  eval_step = jax.jit(eval_fn, out_shardings=distributed.batch_sharding(mesh))
  return graphdef, state, train_step, eval_step, mesh, len(specs)


def _mean(acc: list[dict]) -> dict:
  keys = acc[0].keys()
  return {k: np.mean([np.asarray(m[k]) for m in acc], axis=0) for k in keys}


def _flatten_replicas(prefix: str, values: dict, n: int) -> dict:
  out = {}
  for k, v in values.items():
    v = np.asarray(v)
    if n > 1 and v.ndim >= 1 and v.shape[0] == n:
      for i in range(n):
        out[f"{prefix}/{k}/replica{i}"] = v[i]
      out[f"{prefix}/{k}"] = v.mean(axis=0)
    else:
      out[f"{prefix}/{k}"] = v
  return out


def train(config, workdir: str, task, progress: bool = True, stop_after: int | None = None) -> dict[str, Any]:
  """Trains `task` per `config` in `workdir` (resuming if it holds a checkpoint); returns the last metrics.

  `stop_after` ends this invocation after that many steps without a final checkpoint, as a pre-empted job
  would (time-boxed cluster slots re-queue the same command; it resumes from the last checkpoint).
  """
  distributed.maybe_initialize()
  accelerator.resolve_model_config(config)   # config.json records the depthwise formulation that was built
  profiler = accelerator.StepProfiler(workdir, accelerator.profile_window(config))
  write_config(config, workdir)
  graphdef, state, train_step, eval_step, mesh, n_rep = build(config, task)
  local_batch = distributed.check_batch_size(int(config.input.batch_size), mesh)
  train_iter = task.train_iterator(config, local_batch, jax.process_index(), jax.process_count())
  tc = config.train
  ckpt = ckpt_lib.Checkpointer(os.path.join(workdir, "checkpoints"), keep=int(tc.get("keep", 3)),
                               save_every=int(tc.get("ckpt_every", 1000)), async_save=bool(tc.get("async", True)))
  start = 0
  if ckpt.latest_step() is not None:
    state = ckpt.restore(ckpt_lib.abstract_like(state), train_iter)
    start = int(np.asarray(state.step).reshape(-1)[0])
  elif config.get("init_from", ""):
    # Only a fresh run starts from another run's weights: a resumed one has its own checkpoint.
    state = distributed.replicate(restore.init_from(state, str(config.init_from), n_rep), mesh)
  # Rows a killed run logged after its last checkpoint are of steps it trains again: the writer drops them.
  writer = metrics_lib.MetricWriter(workdir, tensorboard=bool(tc.get("tensorboard", True)), start_step=start)
  total = int(tc.steps)
  bar = metrics_lib.Progress(total, start, desc=f"train {getattr(task, 'name', '')}", enabled=progress)
  acc, last, t0 = [], {}, time.perf_counter()
  log_every, eval_every = int(tc.get("log_every", 50)), int(tc.get("eval_every", 0))
  end = total if stop_after is None else min(total, start + int(stop_after))
  leaves = train_step.leaves(state)
  for step in range(start, end):
    profiler.at(step, leaves)
    batch = distributed.put_batch(next(train_iter), mesh)
    leaves, m = train_step.on_leaves(leaves, batch)
    acc.append(m)
    done = step + 1
    if done % log_every == 0 or done == total:
      m_host = _mean(jax.device_get(acc))
      dt = time.perf_counter() - t0
      logged = _flatten_replicas("train", m_host, n_rep)
      logged["train/samples_per_s"] = len(acc) * int(config.input.batch_size) / max(dt, 1e-9)
      last = writer.write(done, logged)
      bar.update(len(acc), loss=float(np.mean(m_host["loss"])))
      acc, t0 = [], time.perf_counter()
    if eval_every and (done % eval_every == 0 or done == total) and hasattr(task, "evaluate"):
      last.update(writer.write(done, evaluate(task, config, train_step.state(leaves), eval_step, mesh, n_rep)))
    if ckpt.should_save(done, force=(done == total)):
      # The next step donates `state`, and orbax leaves it to the caller not to touch buffers an async
      # write may still read: the write gets its own copy (one copy per save, not per step).
      ckpt.save(done, jax.tree.map(jnp.copy, train_step.state(leaves)), train_iter, force=(done == total))
  state = train_step.state(leaves)
  profiler.stop(state)
  bar.close()
  ckpt.close()
  writer.close()
  return {"step": total, "metrics": last, "state": state, "graphdef": graphdef}


def evaluate(task, config, state, eval_step, mesh, n_rep: int) -> dict:
  """Runs the task's evaluations (per replica); names come back as eval/<name>/<metric>[/replicaI].

  The task's `eval_fn` takes this process's rows of a batch and returns the outputs of those rows (numpy):
  every process calls it as often as the others (a collective step), and a task that reads a share of its
  eval set per process combines the shares itself (`distributed.gather_hosts`).
  """
  def eval_fn(s):
    return lambda batch: distributed.host_rows(eval_step(s, distributed.put_batch(batch, mesh)), mesh)

  if n_rep == 1:
    return task.evaluate(config, eval_fn(state))
  out: dict[str, Any] = {}
  for i in range(n_rep):
    res = task.evaluate(config, eval_fn(state_lib.unstack_state(state, i)))
    out.update({f"{k}/replica{i}": v for k, v in res.items()})
  return out
