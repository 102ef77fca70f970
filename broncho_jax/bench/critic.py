"""`broncho bench critic`: latency of one world-model critic decision on this CPU, and its cost at paper size.

- decision_s_p50: the `small` config (VAE 16x22x4 latents, DiT dim 128 x 4 blocks), 6 candidates x 5 steps,
  few-step DDIM, from uint8 frames to (scores, best) through `agents.critic.Critic` (host checks, jitted
  `rank_candidates`, results back on the host): the median of >= 10 calls after two warm-up calls (the first
  compiles). The goal is <= 1 s, inside the 3 s dwell window. Latency does not depend on the weights' values:
  a trained DiT run is used when its directory is given (its own VAE unless `vae_workdir`), a fresh init of the
  `small` shapes otherwise; `weights` in the output says which.
  The machine is shared: `load_average` is recorded with the figure, since other work on the two cores
  slows it.
- paper_gflops_per_decision: XLA's cost analysis of the compiled paper-size decision (random-init shapes only;
  compiled, never run). XLA counts a while loop's body ONCE whatever its trip count (checked on every run: the
  lowered decision's count is the same for 1 and for `ddim_steps` DDIM steps), and every sampler is one
  `lax.scan`, so the total is
      cost(decision) + (ddim_steps - 1) * cost(one denoising step: the DiT over the K candidate windows),
  both from `jax.jit(...).lower(...).compile().cost_analysis()`; `paper_flops_method` says so in the output.
"""
from __future__ import annotations

import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.agents import critic as critic_lib
from broncho_jax.export import critic as critic_export

CANDIDATES, STEPS = 6, 5


def _inputs(image_shape, history: int, seed: int = 0):
  rng = np.random.default_rng(seed)
  frames = rng.integers(0, 256, (history,) + tuple(image_shape), dtype=np.uint8)
  target = rng.integers(0, 256, tuple(image_shape), dtype=np.uint8)
  # The six motion actions, each held for the whole rollout (as in the critic accuracy evaluation).
  candidates = np.repeat(np.arange(CANDIDATES, dtype=np.int32)[:, None], STEPS, axis=1)
  return frames, candidates, target


def decision_latency(critic: critic_lib.Critic, calls: int = 10, warmup: int = 2) -> dict:
  if calls < 1:
    raise ValueError(f"calls must be >= 1, got {calls}")
  frames, candidates, target = _inputs(critic.params.image_shape, critic.context_frames)
  t0 = time.perf_counter()
  critic(frames, candidates, target)
  compile_s = time.perf_counter() - t0
  for _ in range(max(warmup - 1, 0)):
    critic(frames, candidates, target)
  times = []
  for _ in range(calls):
    t0 = time.perf_counter()
    scores, _ = critic(frames, candidates, target)
    times.append(time.perf_counter() - t0)
  if not np.all(np.isfinite(scores)):
    raise RuntimeError(f"the critic returned non-finite scores {scores}")
  return {"decision_s_p50": float(np.median(times)), "decision_s_p90": float(np.percentile(times, 90)),
          "decision_s_min": float(np.min(times)), "calls": int(calls), "first_call_s": float(compile_s)}


def _flops(stage) -> float:
  """Total flops of a jax Lowered or Compiled stage's cost analysis."""
  ca = stage.cost_analysis()
  ca = ca[0] if isinstance(ca, (list, tuple)) else ca
  return float(ca["flops"])


def decision_flops(variant: str = "paper", ddim_steps: int = 4, net: str = "alex") -> dict:
  """FLOPs of one decision (6 candidates x 5 steps) at `variant` size from XLA's cost analysis (see above)."""
  from broncho_jax.models import dit as dit_lib
  params = critic_export.params_from_configs(*critic_export.experiment_configs(variant), abstract=True, net=net)
  if params.max_steps < STEPS:
    raise ValueError(f"{variant}: the DiT rolls out {params.max_steps} steps, the decision needs {STEPS}")
  sds = jax.ShapeDtypeStruct
  image = tuple(params.image_shape)
  key = jax.eval_shape(lambda: critic_lib.critic_key(0))
  t0 = time.perf_counter()
  lower = lambda steps: critic_lib.rank_candidates.lower(  # noqa: E731
      params, sds((params.context_frames,) + image, jnp.uint8), sds((CANDIDATES, STEPS), jnp.int32),
      sds(image, jnp.uint8), key, ddim_steps=steps, clip_x0=None)
  lowered = lower(ddim_steps)
  decision = lowered.compile()
  # Does this XLA count the DDIM loop once? (Yes in jax 0.10: the count does not change with the steps.)
  loop_once = ddim_steps == 1 or _flops(lower(1)) == _flops(lowered)

  def one_step(dit_state, x_KxFxHxWxC, actions_KxS):
    # One DDIM step's model evaluation exactly as the sampler calls it: vmapped over the candidates, batch 1.
    model_fn = dit_lib.make_model_fn(params.dit_graphdef, dit_state)
    f = x_KxFxHxWxC.shape[1]
    t = jnp.where(jnp.arange(f) < params.context_frames, 0, 999).astype(jnp.int32)[None]   # (1, F)
    return jax.vmap(lambda x, a: model_fn(x[None], t, a[None])[0])(x_KxFxHxWxC, actions_KxS)

  z = sds((CANDIDATES, params.context_frames + STEPS) + _latent_shape(variant), jnp.float32)
  step = jax.jit(one_step).lower(params.dit, z, sds((CANDIDATES, STEPS), jnp.int32)).compile()
  once, per_step = _flops(decision), _flops(step)
  total = once + (ddim_steps - 1) * per_step if loop_once else once
  return {"gflops_per_decision": total / 1e9, "gflops_decision_as_counted": once / 1e9,
          "gflops_per_denoising_step": per_step / 1e9, "loop_counted_once": bool(loop_once),
          "compile_s": time.perf_counter() - t0}


def _latent_shape(variant: str) -> tuple[int, int, int]:
  from broncho_jax.models import vae as vae_lib
  vae_config, _ = critic_export.experiment_configs(variant)
  return tuple(vae_lib.VAEConfig.from_dict(vae_config.model).latent_shape)


def benchmark_critic(vae_workdir: str | None = None, dit_workdir: str | None = None, *, ddim_steps: int = 4,
                     calls: int = 10, net: str = "alex", paper: bool = True) -> dict:
  """The `broncho bench critic` figures (+ extras); trained `small` runs if `dit_workdir` is given."""
  if dit_workdir:
    critic = critic_export.load_critic(vae_workdir, dit_workdir, ddim_steps=ddim_steps, net=net)
  else:
    critic = critic_export.random_critic("small", ddim_steps=ddim_steps, net=net)
  if critic.steps < STEPS:
    raise ValueError(f"the critic's DiT rolls out {critic.steps} steps, the benchmark needs {STEPS}")
  lat = decision_latency(critic, calls=max(int(calls), 10))
  out = {"decision_s_p50": lat["decision_s_p50"], "candidates": CANDIDATES, "steps": STEPS,
         "ddim_steps": int(ddim_steps)}
  if paper:
    fl = decision_flops("paper", ddim_steps=ddim_steps, net=net)
    out["paper_gflops_per_decision"] = fl["gflops_per_decision"]
    out["paper_flops_method"] = ("compiled cost_analysis: decision (DDIM loop body counted once by XLA) + "
                                 "(ddim_steps - 1) x one denoising step" if fl["loop_counted_once"] else
                                 "compiled cost_analysis of the decision (XLA counted every DDIM step)")
    out["paper_gflops_per_denoising_step"] = fl["gflops_per_denoising_step"]
    out["paper_compile_s"] = fl["compile_s"]
  out.update({k: v for k, v in lat.items() if k != "decision_s_p50"})
  out.update({"goal_s": 1.0, "meets_goal": lat["decision_s_p50"] <= 1.0, "config": "small", "lpips_net": net,
              "weights": critic.source.get("weights", "trained"), "device": jax.devices()[0].device_kind,
              "cpu_count": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()],
              "machine": platform.machine()})
  return out
