"""Diffusion schedule, noising, L_diff masking and the DDPM/DDIM rollouts against unrolled float64 references.

The references are Python loops over the update rules as written in the papers (DDPM: the paper's
x_{t-1} = 1/sqrt(alpha_t) (x_t - (1-alpha_t)/sqrt(1-alphabar_t) eps) + sigma_t z; DDIM: Song et al. eq. 12),
in float64 numpy, fed the same standard-normal draws (`fold_in(key, step)`), with an analytic noise model,
so the scan, its indexing (start at T-1, no noise on the last step) and the context write-back are checked
against an independent implementation.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from broncho_jax.models import diffusion

T_SMALL = 40
SHAPE = (2, 3, 4, 5, 2)   # (B, F, h, w, c)
H_CTX = 1


def toy_model(x, t, actions):
  """An eps model that depends on x, on each frame's timestep and on the actions (B, K) of future frames."""
  k = actions.shape[1]
  a = jnp.concatenate([jnp.zeros((x.shape[0], x.shape[1] - k)), actions.astype(jnp.float32)], axis=1)
  coeff = (0.2 + 0.3 * t.astype(jnp.float32) / T_SMALL + 0.05 * a)
  return coeff.reshape(coeff.shape + (1,) * (x.ndim - 2)) * x + 0.01 * a.reshape(a.shape + (1,) * (x.ndim - 2))


def toy_model_np(x, t, actions):
  k = actions.shape[1]
  a = np.concatenate([np.zeros((x.shape[0], x.shape[1] - k)), actions.astype(np.float64)], axis=1)
  coeff = 0.2 + 0.3 * t / T_SMALL + 0.05 * a
  return coeff.reshape(coeff.shape + (1,) * (x.ndim - 2)) * x + 0.01 * a.reshape(a.shape + (1,) * (x.ndim - 2))


def _inputs(seed=0):
  rng = np.random.default_rng(seed)
  ctx = rng.normal(size=(SHAPE[0], H_CTX) + SHAPE[2:]).astype(np.float32)
  actions = rng.integers(0, 7, (SHAPE[0], SHAPE[1] - H_CTX)).astype(np.int32)
  return jnp.asarray(ctx), jnp.asarray(actions)


def _np_schedule(T):
  betas = np.linspace(1e-4, 0.02, T, dtype=np.float64)
  abar = np.cumprod(1 - betas)
  return betas, 1 - betas, abar


def _normal(key, i, shape):
  return np.asarray(jax.random.normal(jax.random.fold_in(key, i), shape, jnp.float32), np.float64)


def test_linear_schedule_matches_ddpm_constants():
  s = diffusion.linear_schedule()
  assert s.num_timesteps == 1000 and s.betas.dtype == jnp.float32
  assert float(s.betas[0]) == pytest.approx(1e-4) and float(s.betas[-1]) == pytest.approx(0.02)
  # alphabar_T of Ho et al.'s schedule (sqrt = 0.00635 is the residual signal at t = T).
  assert float(s.alphas_cumprod[-1]) == pytest.approx(4.0358e-05, rel=1e-4)
  assert float(s.alphas_cumprod_prev[0]) == 1.0 and float(s.posterior_variance[0]) == 0.0
  with pytest.raises(ValueError, match="beta"):
    diffusion.linear_schedule(10, 0.5, 0.1)


def test_noised_window_keeps_context_clean_and_t_zero():
  s = diffusion.linear_schedule(T_SMALL)
  z = jnp.asarray(np.random.default_rng(1).normal(size=SHAPE), jnp.float32)
  x, t_frames, noise = diffusion.noised_window(s, z, H_CTX, jax.random.key(0))
  np.testing.assert_array_equal(np.asarray(x[:, :H_CTX]), np.asarray(z[:, :H_CTX]))
  assert (np.asarray(t_frames[:, :H_CTX]) == 0).all() and (np.asarray(noise[:, :H_CTX]) == 0).all()
  t = np.asarray(t_frames[:, H_CTX])
  abar = _np_schedule(T_SMALL)[2][t].reshape(-1, 1, 1, 1, 1)
  want = np.sqrt(abar) * np.asarray(z[:, H_CTX:]) + np.sqrt(1 - abar) * np.asarray(noise[:, H_CTX:])
  np.testing.assert_allclose(np.asarray(x[:, H_CTX:]), want, atol=1e-5)


def test_epsilon_loss_ignores_context_frames():
  rng = np.random.default_rng(2)
  eps, pred = (jnp.asarray(rng.normal(size=SHAPE), jnp.float32) for _ in range(2))
  loss = diffusion.epsilon_loss(pred, eps, H_CTX)
  np.testing.assert_allclose(float(loss), np.mean((np.asarray(pred) - np.asarray(eps))[:, H_CTX:] ** 2), rtol=1e-5)
  assert float(diffusion.epsilon_loss(pred.at[:, :H_CTX].set(100.0), eps, H_CTX)) == pytest.approx(float(loss))


@pytest.mark.parametrize("variance", ["posterior", "beta"])
def test_ddpm_scan_matches_unrolled_paper_rule(variance):
  s = diffusion.linear_schedule(T_SMALL)
  ctx, actions = _inputs()
  key = jax.random.key(3)
  got = diffusion.ddpm_sample(toy_model, ctx, actions, key, s, n_future=SHAPE[1] - H_CTX, variance=variance)
  betas, alphas, abar = _np_schedule(T_SMALL)
  abar_prev = np.concatenate([[1.0], abar[:-1]])
  sig2 = betas * (1 - abar_prev) / (1 - abar) if variance == "posterior" else betas
  x = np.concatenate([np.asarray(ctx, np.float64), _normal(key, T_SMALL, (SHAPE[0], SHAPE[1] - H_CTX) + SHAPE[2:])],
                     axis=1)
  for i in range(T_SMALL - 1, -1, -1):   # the paper's t = i + 1, from T down to 1
    t = np.where(np.arange(SHAPE[1]) < H_CTX, 0, i)[None].repeat(SHAPE[0], 0)
    eps = toy_model_np(x, t, np.asarray(actions))
    x = (x - (1 - alphas[i]) / np.sqrt(1 - abar[i]) * eps) / np.sqrt(alphas[i])
    if i > 0:
      x = x + np.sqrt(sig2[i]) * _normal(key, i, SHAPE)
    x[:, :H_CTX] = np.asarray(ctx)
  np.testing.assert_allclose(np.asarray(got), x, rtol=1e-4, atol=1e-4)


def test_ddim_scan_matches_unrolled_reference():
  s = diffusion.linear_schedule(T_SMALL)
  ctx, actions = _inputs(1)
  key = jax.random.key(4)
  steps = 5
  got = diffusion.ddim_sample(toy_model, ctx, actions, key, s, n_future=SHAPE[1] - H_CTX, steps=steps)
  ts = diffusion.ddim_timesteps(T_SMALL, steps)
  assert ts[0] == T_SMALL - 1 and len(ts) == steps and (np.diff(ts) < 0).all()
  _, _, abar = _np_schedule(T_SMALL)
  x = np.concatenate([np.asarray(ctx, np.float64), _normal(key, T_SMALL, (SHAPE[0], SHAPE[1] - H_CTX) + SHAPE[2:])],
                     axis=1)
  for j, t in enumerate(ts):
    a_prev = abar[ts[j + 1]] if j + 1 < len(ts) else 1.0
    tf = np.where(np.arange(SHAPE[1]) < H_CTX, 0, t)[None].repeat(SHAPE[0], 0)
    eps = toy_model_np(x, tf, np.asarray(actions))
    x0 = (x - np.sqrt(1 - abar[t]) * eps) / np.sqrt(abar[t])
    x = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps
    x[:, :H_CTX] = np.asarray(ctx)
  np.testing.assert_allclose(np.asarray(got), x, rtol=1e-4, atol=1e-4)


def test_ddim_with_every_step_and_eta_one_is_ddpm():
  s = diffusion.linear_schedule(T_SMALL)
  ctx, actions = _inputs(2)
  key = jax.random.key(5)
  a = diffusion.ddpm_sample(toy_model, ctx, actions, key, s, n_future=2, variance="posterior")
  b = diffusion.ddim_sample(toy_model, ctx, actions, key, s, n_future=2, steps=T_SMALL, eta=1.0)
  np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_samplers_are_deterministic_given_a_key_and_keep_context_bit_exact(sampler):
  s = diffusion.linear_schedule(T_SMALL)
  ctx, actions = _inputs(3)

  def loud(x, t, a):   # large noise predictions on every frame, context included
    return toy_model(x, t, a) + 5.0

  kw = {"steps": 4} if sampler == "ddim" else {}
  run = jax.jit(lambda k: diffusion.sample(loud, ctx, actions, k, s, n_future=2, sampler=sampler, **kw))
  a, b, c = run(jax.random.key(7)), run(jax.random.key(7)), run(jax.random.key(8))
  np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert not np.allclose(np.asarray(a[:, H_CTX:]), np.asarray(c[:, H_CTX:]))
  np.testing.assert_array_equal(np.asarray(a[:, :H_CTX]), np.asarray(ctx))


def test_candidates_share_noise_so_only_actions_change_the_rollout():
  s = diffusion.linear_schedule(T_SMALL)
  ctx, _ = _inputs(4)
  cands = jnp.asarray([[0, 0], [3, 5], [0, 0]], jnp.int32)
  key = jax.random.key(9)
  out = diffusion.sample_candidates(toy_model, ctx[0], cands, key, s, sampler="ddpm")
  assert out.shape == (3, H_CTX + 2) + SHAPE[2:]
  np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(out[2]))   # same actions, same noise
  assert not np.allclose(np.asarray(out[0]), np.asarray(out[1]))
  single = diffusion.ddpm_sample(toy_model, ctx[:1], cands[1:2], key, s, n_future=2)
  np.testing.assert_allclose(np.asarray(out[1]), np.asarray(single[0]), rtol=1e-5, atol=1e-6)


def test_bad_arguments_are_named():
  s = diffusion.linear_schedule(T_SMALL)
  ctx, actions = _inputs()
  with pytest.raises(ValueError, match="variance"):
    diffusion.ddpm_sample(toy_model, ctx, actions, jax.random.key(0), s, n_future=2, variance="learned")
  with pytest.raises(ValueError, match="steps"):
    diffusion.ddim_timesteps(T_SMALL, T_SMALL + 1)
  with pytest.raises(ValueError, match="sampler"):
    diffusion.sample(toy_model, ctx, actions, jax.random.key(0), s, n_future=2, sampler="pndm")


def test_ddim_clip_bounds_the_predicted_clean_latents():
  s = diffusion.linear_schedule(T_SMALL)
  ctx, actions = _inputs(5)
  loud = lambda x, t, a: toy_model(x, t, a) - 3.0   # noqa: E731 - eps far off: unclipped x0 runs away
  free = diffusion.ddim_sample(loud, ctx, actions, jax.random.key(1), s, n_future=2, steps=4)
  clipped = diffusion.ddim_sample(loud, ctx, actions, jax.random.key(1), s, n_future=2, steps=4, clip_x0=0.5)
  assert float(jnp.abs(free[:, H_CTX:]).max()) > 0.5
  assert float(jnp.abs(clipped[:, H_CTX:]).max()) <= 0.5 + 1e-6   # the last step returns x0 itself
