"""Benchmarks of the reactive agent on this machine: control-step latency and training throughput.

`benchmark_policy()` returns
  {"step_ms_p50_late", "step_ms_p99_late", "step_ms_p50_early", "step_ms_p99_early",
   "train_samples_per_s", "batch", "params"}
- step_ms_*: the streaming control step (policy_step.stream_step) at batch 1 in steady state: a new frame every
  call, the goal unchanged (late fusion: its embedding cached, one backbone pass; early fusion: two passes);
  all step variants run round-robin in chunks of 10 calls (`bench_streams`), so their ratios are comparable;
- train_samples_per_s: a full jitted train step at `batch` (forward in training mode with BatchNorm batch
  statistics, dropout and drop-connect; softmax cross-entropy; backward; AdamW) on random data;
- params: parameters of the (early-fusion) network;
- step_ms_p50_{late,early}_bf16: the same step with `stream_params(matmul_dtype=bfloat16)` (every dot's kernel
  in bfloat16, float32 accumulation): a batch-1 step is bound by the weight bytes it streams from memory;
- step_ms_p50_{late,early}_int8: `stream_params(**policy_step.INT8_STEP)`: the transformer, projection and MLP
  kernels and the backbones' wide pointwise convs (stage 4 on) in int8 with dynamic int8 activations (torch's
  `quantize_dynamic` scheme); depthwise convs, stems and squeeze-excite in float32;
- int8_top1_agreement / int8_logit_max_rel_err: the int8 step against the float32 step on the same frames
  (a randomly initialised network on random frames; the closing note of issue 4 measures a trained one);
- allocator: the process's memory allocator (`broncho` preloads mimalloc, see broncho_jax/allocator.py; under
  glibc the train step spends ~40% of its time in page faults).

The train step timed is the shared training core's (`broncho_jax.train.state.make_train_step`), so the
figure is what `broncho train` runs.

With torch importable (it is not a dependency), the same network in PyTorch eager runs beside ours, taking turns
with it (`bench_torch`): torch_version, torch_eager_train_samples_per_s_{nchw,channels_last},
train_speedup_vs_torch_eager (ours / the faster torch format: the issue's goal is 1.5),
torch_eager_step_ms_p50_{late,early} (the faster format) and step_speedup_vs_torch_eager_{late,early}.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from broncho_jax import allocator, timing
from broncho_jax.models import policy_step
from broncho_jax.bench import torch_policy as bench_torch
from broncho_jax.models.gnm import build_policy
from broncho_jax.models.reactive import count_params
from broncho_jax.constants import FRAME_HW

def random_batch(key: jax.Array, batch: int, context: int, hw: tuple[int, int] = FRAME_HW,
                 num_actions: int = 7) -> dict[str, jax.Array]:
  k1, k2, k3 = jax.random.split(key, 3)
  action = jax.random.randint(k3, (batch,), 0, num_actions)
  return {"obs": jax.random.uniform(k1, (batch, context + 1) + hw + (3,)),
          "goal": jax.random.uniform(k2, (batch,) + hw + (3,)),
          "action": action, "acceptable": jax.nn.one_hot(action, num_actions) > 0}


class _StreamCase:
  """One prepared streaming step (a model and its `stream_params` options); each call is one timed cycle."""

  def __init__(self, model: nnx.Module, frames: list[jax.Array], **prepare: Any):
    self.params = policy_step.stream_params(model, **prepare)
    self.frames, self.goal, self.calls = frames, frames[0], 0
    state = policy_step.init_stream_state(self.params, 1)
    _, _, self.state = policy_step.stream_step(self.params, state, frames[0], self.goal, jnp.ones((1,), bool))
    self.same = jnp.zeros((1,), bool)

  def __call__(self) -> None:
    frame = self.frames[self.calls % len(self.frames)]
    self.calls += 1
    logits, topk, self.state = policy_step.stream_step(self.params, self.state, frame, self.goal, self.same)
    jax.block_until_ready((logits, topk))


def bench_streams(cases: dict[str, tuple[nnx.Module, dict]], steps: int = 100, warmup: int = 5,
                  hw: tuple[int, int] = FRAME_HW, seed: int = 0, chunk: int = 10,
                  extra: dict[str, Callable[[], Any]] | None = None) -> dict[str, tuple[float, float]]:
  """{name: (p50, p99) ms} of batch-1 streaming steps, a fresh frame each call and the goal unchanged.

  `cases` maps a name to (model, `stream_params` options); `extra` adds ready-made steps (the torch baseline).
  They run round-robin in chunks of `chunk` steps (`timing.interleaved_times`), so a slow spell of a shared
  machine falls on all of them alike.
  """
  frames = np.random.default_rng(seed).random((8, 1) + hw + (3,), np.float32)
  frames = [jax.device_put(f) for f in frames]   # on device before timing: the runtime's camera path is separate
  runs = {name: _StreamCase(model, frames, **prepare) for name, (model, prepare) in cases.items()}
  times = timing.interleaved_times({**runs, **(extra or {})}, steps, warmup, chunk)
  return {name: timing.percentiles_ms(t) for name, t in times.items()}


class _TrainCase:
  """The shared trainer's jitted step (forward in training mode, cross-entropy, backward, AdamW as ViNT:
  lr 5e-4, weight decay 0.01) on a fixed random batch; each call is one step on the donated state."""

  def __init__(self, variant: str, batch: int, seed: int, fusion: str, **overrides: Any):
    from ml_collections import ConfigDict

    from broncho_jax.models.reactive import reactive_config
    from broncho_jax.train import state as state_lib
    from broncho_jax.train.tasks.reactive import ReactiveTask
    task = ReactiveTask()
    cfg = ConfigDict({"model": reactive_config(variant, fusion=fusion, **overrides).to_dict()})   # e.g. dtype
    tx = optax.adamw(5e-4, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.01)
    graphdef, self.state = state_lib.init_state(task, cfg, tx, seed)
    self.step_fn = state_lib.LeafStep(state_lib.make_train_step(task, graphdef, tx), self.state)   # as `broncho train`
    self.state = self.step_fn.leaves(self.state)
    self.data = random_batch(jax.random.key(seed), batch, cfg.model.context_size)

  def __call__(self) -> None:
    self.state, metrics = self.step_fn.on_leaves(self.state, self.data)
    jax.block_until_ready(metrics)


def train_rates(cases: dict[str, Callable[[], Any]], batch: int, steps: int = 5, warmup: int = 2
                ) -> dict[str, float]:
  """{name: samples/s} from the median step time, the cases taking turns one step at a time."""
  times = timing.interleaved_times(cases, steps, warmup, chunk=1)
  return {name: float(batch / np.median(t)) for name, t in times.items()}


def bench_train(variant: str = "paper", batch: int = 32, steps: int = 5, warmup: int = 2, seed: int = 0,
                fusion: str = "early") -> float:
  """Training samples/s of the shared trainer's jitted step on random data; median step time over `steps`."""
  return train_rates({"jax": _TrainCase(variant, batch, seed, fusion)}, batch, steps, warmup)["jax"]


def benchmark_train_variants(variants: tuple[str, ...] = ("small", "cpu"), batch: int = 64, steps: int = 10,
                             warmup: int = 3, seed: int = 0) -> dict[str, Any]:
  """`broncho bench train`: training samples/s of reactive variants through the shared trainer's jitted step
  (early fusion, random frames), the variants taking turns step by step in this one process, so the ratio
  is fair on a shared machine. `speedup_<v>_vs_<first>` divides each rate by the first variant's."""
  rates = train_rates({v: _TrainCase(v, batch, seed, "early") for v in variants}, batch, steps, warmup)
  out: dict[str, Any] = {f"train_samples_per_s_{v}": round(r, 2) for v, r in rates.items()}
  for v in variants[1:]:
    out[f"speedup_{v}_vs_{variants[0]}"] = round(rates[v] / rates[variants[0]], 2)
  out.update({"batch": batch, "steps": steps, "allocator": allocator.current()})
  return out


def benchmark_policy(variant: str = "paper", stream_steps: int = 100, train_steps: int = 5, batch: int = 32,
                     seed: int = 0, train: bool = True, torch_reference: bool | None = None) -> dict[str, Any]:
  """The reactive agent's benchmark JSON (see the module docstring). `train=False` skips the train step;
  `torch_reference` None times the PyTorch baseline when torch is importable, True requires it."""
  if torch_reference is None:
    torch_reference = bench_torch.available()
  elif torch_reference and not bench_torch.available():
    raise RuntimeError("the PyTorch baseline needs torch (not a dependency): pip install torch")
  late = build_policy("reactive", variant, seed=seed, fusion="late")
  early = build_policy("reactive", variant, seed=seed, fusion="early")
  extra = bench_torch.stream_cases(late.cfg, early.cfg, seed) if torch_reference else {}
  t = bench_streams({"late": (late, {}), "early": (early, {}),
                     "late_bf16": (late, {"matmul_dtype": jnp.bfloat16}),
                     "early_bf16": (early, {"matmul_dtype": jnp.bfloat16}),
                     "late_int8": (late, policy_step.INT8_STEP), "early_int8": (early, policy_step.INT8_STEP)},
                    stream_steps, seed=seed, extra=extra)
  (p50_late, p99_late), (p50_early, p99_early) = t["late"], t["early"]
  bf16_late, bf16_early = t["late_bf16"][0], t["early_bf16"][0]
  int8_late, int8_early = t["late_int8"][0], t["early_int8"][0]
  agreement, rel_err = int8_agreement(late, seed=seed)
  rates: dict[str, float] = {}
  if train:
    cases = {"jax": _TrainCase(variant, batch, seed, "early")}
    if torch_reference:
      cases.update(bench_torch.train_cases(early.cfg, batch, seed))
    # 5 warm-up steps each: eager torch gets faster over its first few steps (oneDNN primitive caches)
    rates = train_rates(cases, batch, train_steps, warmup=5)
  out = {"step_ms_p50_late": round(p50_late, 3), "step_ms_p99_late": round(p99_late, 3),
         "step_ms_p50_early": round(p50_early, 3), "step_ms_p99_early": round(p99_early, 3),
         "train_samples_per_s": round(rates["jax"], 2) if train else None,
         "batch": batch, "params": count_params(early),
         "step_ms_p50_late_bf16": round(bf16_late, 3), "step_ms_p50_early_bf16": round(bf16_early, 3),
         "step_ms_p50_late_int8": round(int8_late, 3), "step_ms_p50_early_int8": round(int8_early, 3),
         "int8_top1_agreement": round(agreement, 4), "int8_logit_max_rel_err": round(rel_err, 5),
         "allocator": allocator.current()}
  if torch_reference:
    out.update(bench_torch.report(rates.get("jax"), {k: v for k, v in rates.items() if k != "jax"},
                                  {"late": p50_late, "early": p50_early},
                                  {k: v[0] for k, v in t.items() if k.startswith("torch_")}))
  return out


def int8_agreement(model: nnx.Module, batch: int = 64, hw: tuple[int, int] = FRAME_HW, seed: int = 0
                   ) -> tuple[float, float]:
  """(top-1 agreement, max |logit difference| / max |logit|) of the int8 against the float32 forward."""
  rng = np.random.default_rng(seed)
  t = model.cfg.context_size + 1
  obs = jnp.asarray(rng.random((batch, t) + hw + (3,), np.float32))
  goal = jnp.asarray(rng.random((batch,) + hw + (3,), np.float32))
  check = policy_step.quantization_agreement(model, "int8", obs, goal)
  return check["top1_agreement"], check["logit_max_rel_err"]
