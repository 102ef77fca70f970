"""Denoising diffusion for the latent world model: schedule, forward noising, epsilon loss, DDPM/DDIM rollouts.

The paper (World model Implementation) trains epsilon prediction on future latents only, with the history
latents as clean conditioning, and samples with the DDPM ancestral rule
  x_{t-1} = 1/sqrt(alpha_t) (x_t - (1 - alpha_t)/sqrt(1 - alphabar_t) eps_theta(x_t, t, a)) + sigma_t z.
Everything here is model-agnostic: a `ModelFn` maps (x_BxFx..., per-frame timesteps t_BxF, actions) to the
predicted noise of every frame, and the actions pass through to it untouched.

Conventions (why they matter):
- Timestep indices run 0..T-1; index i is the paper's t = i + 1. Sampling starts at index T-1: a port that
  starts at T reads past the table, and JAX clamps the gather silently (a known pitfall of JAX ports).
- The schedule is computed in float64 (alphabar is a product of 1000 factors; float32 drifts in the tail) and
  stored as float32 arrays, so it is an ordinary pytree under jit.
- Each sampler is one `lax.scan` over its timesteps; the clean context latents are written back after every
  step, so the context the model sees never drifts and comes out bit-exact.
- Noise of step i is drawn from `fold_in(key, i)`, so a rollout is a pure function of its key, and
  `sample_candidates` vmaps over candidate action sequences with the key unmapped: every candidate sees the
  same initial and per-step noise, and their ranking reflects the actions, not the draws.
"""
from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# model_fn(x_BxFx..., t_BxF int32, actions) -> eps_BxFx... (same shape as x)
ModelFn = Callable[[jax.Array, jax.Array, Any], jax.Array]
VARIANCES = ("posterior", "beta")


@struct.dataclass
class Schedule:
  """Per-timestep constants of a DDPM noise schedule, float32, index i = paper's t = i + 1."""
  betas: jax.Array
  alphas: jax.Array
  alphas_cumprod: jax.Array
  alphas_cumprod_prev: jax.Array       # alphabar_{t-1}, with alphabar_0 = 1
  posterior_variance: jax.Array        # tilde beta_t = beta_t (1 - alphabar_{t-1}) / (1 - alphabar_t)

  @property
  def num_timesteps(self) -> int:
    return int(self.betas.shape[0])


def linear_schedule(num_timesteps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02) -> Schedule:
  """Ho et al.'s linear beta schedule (IRASim's too), computed in float64."""
  if num_timesteps < 2:
    raise ValueError(f"num_timesteps must be >= 2, got {num_timesteps}")
  if not 0.0 < beta_start <= beta_end < 1.0:
    raise ValueError(f"need 0 < beta_start <= beta_end < 1, got {beta_start}, {beta_end}")
  betas = np.linspace(beta_start, beta_end, num_timesteps, dtype=np.float64)
  alphas = 1.0 - betas
  abar = np.cumprod(alphas)
  abar_prev = np.concatenate([[1.0], abar[:-1]])
  post = betas * (1.0 - abar_prev) / (1.0 - abar)
  f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
  return Schedule(betas=f32(betas), alphas=f32(alphas), alphas_cumprod=f32(abar), alphas_cumprod_prev=f32(abar_prev),
                  posterior_variance=f32(post))


def _bcast(values_B: jax.Array, like: jax.Array) -> jax.Array:
  """(B,) or (B, F) coefficients broadcast over the trailing axes of `like`."""
  return values_B.reshape(values_B.shape + (1,) * (like.ndim - values_B.ndim))


def q_sample(schedule: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
  """x_t = sqrt(alphabar_t) x0 + sqrt(1 - alphabar_t) eps; t holds indices of shape (B,) or (B, F)."""
  abar = schedule.alphas_cumprod[t]
  return _bcast(jnp.sqrt(abar), x0) * x0 + _bcast(jnp.sqrt(1.0 - abar), x0) * noise


def noised_window(schedule: Schedule, z_BxF: jax.Array, n_context: int, key: jax.Array
                  ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Training input of one batch of windows: (x, per-frame t (B, F), noise).

  One t per window for all its future frames (IRASim's video diffusion); context frames stay clean and
  carry timestep 0, as during sampling. The returned noise is zero on context frames.
  """
  b, f = z_BxF.shape[:2]
  if not 0 <= n_context < f:
    raise ValueError(f"n_context must be in [0, {f}) for {f} frames, got {n_context}")
  k_t, k_n = jax.random.split(key)
  t = jax.random.randint(k_t, (b,), 0, schedule.num_timesteps)
  future = jnp.arange(f) >= n_context
  noise = jax.random.normal(k_n, z_BxF.shape, z_BxF.dtype) * _bcast(future, z_BxF[0])[None]
  t_frames = jnp.where(future[None], t[:, None], 0).astype(jnp.int32)
  x = jnp.where(_bcast(future, z_BxF[0])[None], q_sample(schedule, z_BxF, t_frames, noise), z_BxF)
  return x, t_frames, noise


def epsilon_loss(eps_pred: jax.Array, eps: jax.Array, n_context: int, per_example: bool = False) -> jax.Array:
  """The paper's L_diff: mean squared error of the predicted noise over the future frames only."""
  err = jnp.square(eps_pred[:, n_context:] - eps[:, n_context:]).astype(jnp.float32)
  per = jnp.mean(err.reshape(err.shape[0], -1), axis=1)
  return per if per_example else jnp.mean(per)


def x0_loss(schedule: Schedule, x: jax.Array, t_BxF: jax.Array, eps_pred: jax.Array, x0: jax.Array,
            n_context: int) -> jax.Array:
  """Mean squared error of the clean latent implied by the predicted noise, x0 = (x_t - sqrt(1 - abar) eps) /
  sqrt(abar), over the future frames: the epsilon loss reweighted by 1 / SNR(t). Epsilon MSE weights an x0
  error by SNR(t) = abar / (1 - abar) (1e4 at t = 1, 4e-5 at t = T), so a model whose output is a clean-latent
  correction (dit's warp_prior) would learn only the nearly clean steps; this weights every t alike."""
  abar = _bcast(schedule.alphas_cumprod[t_BxF[:, n_context:]], x[:, n_context:])
  pred = (x[:, n_context:] - jnp.sqrt(1.0 - abar) * eps_pred[:, n_context:]) / jnp.sqrt(abar)
  err = jnp.square(pred - x0[:, n_context:]).astype(jnp.float32)
  return jnp.mean(err)


def _initial_window(x_context: jax.Array, n_future: int, key: jax.Array, schedule: Schedule
                    ) -> tuple[jax.Array, int]:
  """(clean context followed by x_T ~ N(0, I) future frames, number of context frames)."""
  if x_context.ndim < 3:
    raise ValueError(f"x_context must be (B, frames, ...), got shape {x_context.shape}")
  if n_future < 1:
    raise ValueError(f"need at least one future frame, got {n_future}")
  b, h = x_context.shape[:2]
  noise = jax.random.normal(jax.random.fold_in(key, schedule.num_timesteps), (b, n_future) + x_context.shape[2:],
                            x_context.dtype)
  return jnp.concatenate([x_context, noise], axis=1), h


def _write_context(x: jax.Array, x_context: jax.Array) -> jax.Array:
  return jax.lax.dynamic_update_slice_in_dim(x, x_context.astype(x.dtype), 0, axis=1)


def _frame_timesteps(h: int, f: int, b: int, t: jax.Array) -> jax.Array:
  """(B, F) timesteps: 0 on the h clean context frames, t on the future frames."""
  return jnp.broadcast_to(jnp.where(jnp.arange(f) < h, 0, t).astype(jnp.int32), (b, f))


def ddpm_sample(model_fn: ModelFn, x_context: jax.Array, actions: Any, key: jax.Array, schedule: Schedule, *,
                n_future: int, variance: str = "posterior") -> jax.Array:
  """The whole window (B, h+1+n_future, ...) after T ancestral steps of the paper's rule, one `lax.scan`.

  sigma_t^2 is the posterior variance tilde beta_t ("posterior") or beta_t ("beta"), Ho et al.'s two choices;
  no noise is added on the final step (t = 1), which returns the mean. Frames [:h+1] are `x_context` itself.
  """
  if variance not in VARIANCES:
    raise ValueError(f"unknown variance {variance!r}; valid: {VARIANCES}")
  x, h = _initial_window(x_context, n_future, key, schedule)
  b, f = x.shape[:2]
  sig2 = schedule.posterior_variance if variance == "posterior" else schedule.betas

  def step(x, i):
    eps = model_fn(x, _frame_timesteps(h, f, b, i), actions)
    alpha, abar = schedule.alphas[i], schedule.alphas_cumprod[i]
    mean = (x - (1.0 - alpha) / jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(alpha)
    z = jax.random.normal(jax.random.fold_in(key, i), x.shape, x.dtype)
    return _write_context(mean + jnp.where(i > 0, jnp.sqrt(sig2[i]), 0.0) * z, x_context), None

  x, _ = jax.lax.scan(step, x, jnp.arange(schedule.num_timesteps - 1, -1, -1))
  return x


def ddim_timesteps(num_timesteps: int, steps: int) -> np.ndarray:
  """`steps` indices from T-1 down ("trailing" spacing, so the first step is at the noisiest level)."""
  if not 1 <= steps <= num_timesteps:
    raise ValueError(f"steps must be in [1, {num_timesteps}], got {steps}")
  return (np.round(np.arange(num_timesteps, 0, -num_timesteps / steps)).astype(np.int64) - 1)


def ddim_sample(model_fn: ModelFn, x_context: jax.Array, actions: Any, key: jax.Array, schedule: Schedule, *,
                n_future: int, steps: int = 10, eta: float = 0.0, clip_x0: float | None = None) -> jax.Array:
  """The whole window after DDIM (Song et al.) over `steps` timesteps, one `lax.scan`; eta=0 is deterministic
  given the initial noise, and eta=1 with steps=T is DDPM with the posterior variance (same draws).

  `clip_x0` clips each step's predicted clean latent to [-c, c] (pixel-space DDPMs clip to [-1, 1]): with
  standardised latents a few units keeps an imperfect model's early, noisiest steps from blowing up, and the
  noise is then re-derived from the clipped x0 so the step stays consistent."""
  x, h = _initial_window(x_context, n_future, key, schedule)
  b, f = x.shape[:2]
  ts = ddim_timesteps(schedule.num_timesteps, steps)
  prev = np.concatenate([ts[1:], [-1]])

  def step(x, tp):
    t, t_prev = tp[0], tp[1]
    eps = model_fn(x, _frame_timesteps(h, f, b, t), actions)
    abar = schedule.alphas_cumprod[t]
    abar_prev = jnp.where(t_prev >= 0, schedule.alphas_cumprod[jnp.maximum(t_prev, 0)], 1.0)
    x0 = (x - jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(abar)
    if clip_x0 is not None:
      x0 = jnp.clip(x0, -clip_x0, clip_x0)
      eps = (x - jnp.sqrt(abar) * x0) / jnp.sqrt(1.0 - abar)
    sigma = eta * jnp.sqrt((1.0 - abar_prev) / (1.0 - abar) * (1.0 - abar / abar_prev))
    direction = jnp.sqrt(jnp.maximum(1.0 - abar_prev - sigma**2, 0.0)) * eps
    z = jax.random.normal(jax.random.fold_in(key, t), x.shape, x.dtype)
    return _write_context(jnp.sqrt(abar_prev) * x0 + direction + sigma * z, x_context), None

  x, _ = jax.lax.scan(step, x, jnp.asarray(np.stack([ts, prev], axis=1), jnp.int32))
  return x


def sample(model_fn: ModelFn, x_context: jax.Array, actions: Any, key: jax.Array, schedule: Schedule, *,
           n_future: int, sampler: str = "ddim", **kwargs) -> jax.Array:
  """Dispatches to `ddpm_sample` or `ddim_sample` (kwargs: variance, or steps and eta)."""
  if sampler == "ddpm":
    return ddpm_sample(model_fn, x_context, actions, key, schedule, n_future=n_future, **kwargs)
  if sampler == "ddim":
    return ddim_sample(model_fn, x_context, actions, key, schedule, n_future=n_future, **kwargs)
  raise ValueError(f"unknown sampler {sampler!r}; use 'ddpm' or 'ddim'")


def sample_candidates(model_fn: ModelFn, x_context: jax.Array, candidate_actions: jax.Array, key: jax.Array,
                      schedule: Schedule, *, sampler: str = "ddim", **kwargs) -> jax.Array:
  """Rollouts of one context (h+1, ...) under C candidate action sequences (C, K): (C, h+1+K, ...) windows.

  vmapped over the candidates with the key shared, so every candidate is denoised from the same noise.
  """
  if candidate_actions.ndim != 2:
    raise ValueError(f"candidate_actions must be (candidates, K), got shape {candidate_actions.shape}")
  n_future = int(candidate_actions.shape[1])
  one = functools.partial(sample, model_fn, schedule=schedule, n_future=n_future, sampler=sampler, **kwargs)
  return jax.vmap(lambda a: one(x_context[None], a[None], key)[0])(candidate_actions)
