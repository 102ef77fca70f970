"""`broncho bench accelerator`: what a researcher with a GPU or TPU gets, as one JSON object.

Keys (every figure measured on the first device of the default backend):
- backend, device_kind, device_count, process_count, jax_version;
- depthwise: the formulation `depthwise="auto"` builds here ("shift" on CPU, "grouped" on GPU/TPU);
- train_samples_per_s_f32 / train_samples_per_s_bf16: paper-size reactive training (EfficientNet-B0 x 2 +
  transformer, early fusion as trained) through the shared trainer's jitted step (`bench/policy.py`
  `_TrainCase`: training-mode forward, cross-entropy, backward, AdamW, donated state) on random data, float32 and
  `model.dtype=bfloat16`, taking turns step by step (`timing.interleaved_times`); train_batch is the batch they
  ran at: 256 (ViNT's) or, if that runs out of device memory, the largest power of two below it that fits;
- step_ms_p50 / step_ms_p99: the batch-1 streaming control step (`policy_step.stream_step`, early fusion, a new
  frame each call, the goal unchanged), as `broncho bench policy` times it;
- critic_decision_s: one world-model critic decision at paper size (VAE 8x11x4 latents, DiT-B, 6 candidates x 5
  steps, 4 DDIM steps, LPIPS ranking) from uint8 frames to the chosen action (`bench/critic.py`
  `decision_latency`), the median of the timed calls; random weights: latency does not depend on their values;
- dit_train_samples_per_s: the paper-size DiT's training step (1 context + 15 future latent frames, AdamW,
  float32) at dit_batch 64 (the paper config's) or the largest power of two below it that fits;
- reference: the paper's figure to compare with (6.5 ms reactive inference on an RTX 4090);
- quick, sizes, wall_s: `--quick` swaps every paper size for the tiny/small ones and runs a few steps, so that
  the whole benchmark is a smoke test of minutes on a CPU; its figures say nothing about any accelerator.
"""
from __future__ import annotations

import gc
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.bench import critic as bench_critic, policy as bench_policy
from broncho_jax.timing import interleaved_times

PAPER_REACTIVE_INFERENCE_MS_RTX4090 = 6.5   # the paper's reactive agent on an RTX 4090

# (reactive variant, train batch, train steps, stream steps, critic variant, critic calls, DiT variant, DiT batch)
SIZES = {
    "full": dict(reactive="paper", train_batch=256, train_steps=10, stream_steps=100, critic="paper",
                 critic_calls=10, dit="paper", dit_batch=64, dit_steps=10),
    "quick": dict(reactive="tiny", train_batch=8, train_steps=2, stream_steps=10, critic="small",
                  critic_calls=2, dit="tiny", dit_batch=4, dit_steps=2),
}


def environment() -> dict[str, Any]:
  from broncho_jax.models.efficientnet import resolve_depthwise
  devices = jax.devices()
  return {"backend": jax.default_backend(), "device_kind": devices[0].device_kind, "device_count": len(devices),
          "process_count": jax.process_count(), "jax_version": jax.__version__,
          "depthwise": resolve_depthwise("auto")}


def _out_of_memory(e: BaseException) -> bool:
  text = str(e)
  return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def largest_fitting(make: Callable[[int], dict[str, Callable[[], Any]]], batch: int
                    ) -> tuple[int, dict[str, Callable[[], Any]]]:
  """(batch, cases) of the largest batch <= `batch` (halving) at which every case builds and runs one step.

  The first call compiles and allocates, so running it is what shows whether the batch fits in device memory.
  """
  while True:
    try:
      cases = make(batch)
      for call in cases.values():
        call()
      return batch, cases
    except Exception as e:  # XlaRuntimeError carries no subclass per cause: read its message
      if not _out_of_memory(e) or batch == 1:
        raise
      cases = None
      gc.collect()   # drop the failed batch's buffers before trying half of it
      batch //= 2


def reactive_train(variant: str, batch: int, steps: int, seed: int = 0) -> dict[str, Any]:
  """Training samples/s of the reactive agent in float32 and bfloat16 at the largest batch <= `batch`."""
  def make(b):
    return {dtype: bench_policy._TrainCase(variant, b, seed, "early", dtype=dtype)
            for dtype in ("float32", "bfloat16")}

  batch, cases = largest_fitting(make, batch)
  rates = bench_policy.train_rates(cases, batch, steps, warmup=1)
  return {"train_samples_per_s_f32": round(rates["float32"], 2),
          "train_samples_per_s_bf16": round(rates["bfloat16"], 2), "train_batch": batch}


def control_step(variant: str, steps: int, seed: int = 0) -> dict[str, float]:
  """p50/p99 ms of the batch-1 streaming control step (early fusion, float32)."""
  from broncho_jax.models.gnm import build_policy
  model = build_policy("reactive", variant, seed=seed, fusion="early")
  p50, p99 = bench_policy.bench_streams({"early": (model, {})}, steps, warmup=3, seed=seed)["early"]
  return {"step_ms_p50": round(p50, 3), "step_ms_p99": round(p99, 3)}


def critic_decision(variant: str, calls: int) -> dict[str, float]:
  """Median seconds of one critic decision of a freshly initialised `variant` critic (4 DDIM steps)."""
  from broncho_jax.export import critic as critic_export
  critic = critic_export.random_critic(variant, ddim_steps=4)
  lat = bench_critic.decision_latency(critic, calls=calls, warmup=1)
  return {"critic_decision_s": round(lat["decision_s_p50"], 4), "critic_first_call_s": round(lat["first_call_s"], 2)}


class _DiTCase:
  """The shared trainer's jitted DiT step (the `dit` task's loss, AdamW) on fixed random latents."""

  def __init__(self, variant: str, batch: int, seed: int = 0):
    import optax

    from broncho_jax.export import critic as critic_export
    from broncho_jax.models import vae as vae_lib
    from broncho_jax.train import state as state_lib
    from broncho_jax.train.tasks.world_model import DiTTask
    vae_cfg, cfg = critic_export.experiment_configs(variant)
    cfg.model.latent_shape = list(vae_lib.VAEConfig.from_dict(vae_cfg.model).latent_shape)
    task, tx = DiTTask(), optax.adamw(1e-4)
    graphdef, self.state = state_lib.init_state(task, cfg, tx, seed)
    self.step_fn = state_lib.LeafStep(state_lib.make_train_step(task, graphdef, tx), self.state)   # as `broncho train`
    self.state = self.step_fn.leaves(self.state)
    k = int(cfg.input.horizon)
    frames = int(cfg.input.context) + 1 + k
    rng = np.random.default_rng(seed)
    self.data = {"latents": jnp.asarray(rng.standard_normal((batch, frames) + tuple(cfg.model.latent_shape)),
                                        jnp.float32),
                 "actions": jnp.asarray(rng.integers(0, 7, (batch, k)), jnp.int32)}

  def __call__(self) -> None:
    self.state, metrics = self.step_fn.on_leaves(self.state, self.data)
    jax.block_until_ready(metrics)


def dit_train(variant: str, batch: int, steps: int, seed: int = 0) -> dict[str, Any]:
  batch, cases = largest_fitting(lambda b: {"dit": _DiTCase(variant, b, seed)}, batch)
  times = interleaved_times(cases, steps, warmup=1, chunk=1)["dit"]
  return {"dit_train_samples_per_s": round(batch / float(np.median(times)), 2), "dit_batch": batch}


def benchmark_accelerator(quick: bool = False) -> dict[str, Any]:
  """The benchmark's JSON (see the module docstring); `quick` for a CPU smoke test."""
  t0 = time.perf_counter()
  sizes = SIZES["quick" if quick else "full"]
  out = environment()
  out.update(reactive_train(sizes["reactive"], sizes["train_batch"], sizes["train_steps"]))
  out.update(control_step(sizes["reactive"], sizes["stream_steps"]))
  out.update(critic_decision(sizes["critic"], sizes["critic_calls"]))
  out.update(dit_train(sizes["dit"], sizes["dit_batch"], sizes["dit_steps"]))
  out.update({"reference": {"paper_reactive_inference_ms_rtx4090": PAPER_REACTIVE_INFERENCE_MS_RTX4090},
              "quick": bool(quick), "sizes": sizes, "wall_s": round(time.perf_counter() - t0, 1)})
  return out
