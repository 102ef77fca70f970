"""The DiT's warp prior: its composed homographies against rollout_quality's closed-form shift_last and
against hand-composed rotations; an untrained warp-prior DiT samples exactly the warp; the x0 loss's weighting."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from broncho_jax.actions import MOTION_ACTIONS, Action
from broncho_jax.eval import rollout_quality as rq
from broncho_jax.models import diffusion, dit as dit_lib, warp_prior


@pytest.fixture(scope="module")
def image():
  # Smooth content (bilinear sampling of noise would differ only by rounding anyway): a few sinusoids.
  yy, xx = np.mgrid[:64, :85].astype(np.float32)
  return np.stack([0.5 + 0.4 * np.sin(xx / 7 + c) * np.cos(yy / 5 - c) for c in range(3)], -1)


@pytest.mark.parametrize("action", [int(a) for a in MOTION_ACTIONS])
def test_held_action_at_stride_one_is_shift_last(image, action):
  u8 = np.round(image * 255).astype(np.uint8)
  want = rq.shift_last(u8, action, 3)                                     # (3, H, W, 3), closed form per k
  got = warp_prior.warp_latents(jnp.asarray(u8[None], jnp.float32) / 255.0, jnp.full((1, 3), action), 1.0)[0]
  np.testing.assert_allclose(np.asarray(got), want, atol=2e-4)


def test_sequences_compose_as_the_kinematics_do(image):
  k = warp_prior.intrinsics()
  r = lambda a: warp_prior.bend_rotation(int(a), 1)  # noqa: E731
  homs = np.asarray(warp_prior.window_homographies(jnp.asarray([[Action.LEFT, Action.UP, Action.SWITCH]])))[0]
  np.testing.assert_allclose(homs[1], k @ r(Action.LEFT) @ r(Action.UP) @ np.linalg.inv(k), rtol=1e-5, atol=1e-4)
  np.testing.assert_allclose(homs[2], homs[1], atol=1e-6)                 # SWITCH does not move the tip
  # There and back again: the identity, so the warped frame is the frame (zoom depth restored too).
  for pair in ([Action.LEFT, Action.RIGHT], [Action.FORWARD, Action.BACKWARD], [Action.DOWN, Action.UP]):
    back = warp_prior.warp_latents(jnp.asarray(image[None]), jnp.asarray([pair]), 1.0)[0, 1]
    np.testing.assert_allclose(np.asarray(back), image, atol=1e-4)
  # Two forwards from 15 mm: the wall at 11 mm, a zoom of 15 / 11 (a product of 15/13 and 13/11).
  fwd = np.asarray(warp_prior.window_homographies(jnp.asarray([[Action.FORWARD] * 2])))[0, 1]
  np.testing.assert_allclose(fwd[0, 0], 11.0 / 15.0, rtol=1e-6)


def _fresh(warp: bool, T: int):
  # A latent grid of 8 rows: stride 8 on the 64-row frame (the prior needs a divisor), kept small for speed.
  cfg = dit_lib.DiTConfig(latent_shape=(8, 10, 2), patch=2, dim=16, depth=2, heads=2, max_frames=4,
                          warp_prior=warp, warp_num_timesteps=T)
  return nnx.split(dit_lib.DiT(cfg.validate(), rngs=nnx.Rngs(0)))


def test_untrained_warp_prior_dit_rolls_out_the_warp():
  T = 20
  schedule = diffusion.linear_schedule(T)
  ctx = jax.random.normal(jax.random.key(1), (2, 1, 8, 10, 2))
  actions = jnp.asarray([[Action.LEFT] * 3, [Action.FORWARD, Action.UP, Action.UP]])
  want = np.asarray(warp_prior.warp_latents(ctx[:, 0], actions, 8.0))
  warped = dit_lib.make_model_fn(*_fresh(True, T))
  for sampler, kw in (("ddim", {"steps": 4}), ("ddpm", {})):   # DDPM: its last step returns the mean, x0
    out = diffusion.sample(warped, ctx, actions, jax.random.key(2), schedule, n_future=3, sampler=sampler, **kw)
    np.testing.assert_allclose(np.asarray(out[:, 1:]), want, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out[:, :1]), np.asarray(ctx))
  plain = diffusion.sample(dit_lib.make_model_fn(*_fresh(False, T)), ctx, actions, jax.random.key(2), schedule,
                           n_future=3, sampler="ddim", steps=4)
  assert float(np.abs(np.asarray(plain[:, 1:]) - want).mean()) > 0.1      # without the prior: not the warp


def test_x0_loss_is_the_eps_loss_weighted_by_inverse_snr():
  schedule = diffusion.linear_schedule(100)
  key = jax.random.key(3)
  z = jax.random.normal(key, (4, 3, 2, 2, 1))
  x, t_frames, eps = diffusion.noised_window(schedule, z, 1, key)
  eps_pred = eps + 0.1 * jax.random.normal(jax.random.key(4), eps.shape)
  abar = np.asarray(schedule.alphas_cumprod)[np.asarray(t_frames[:, 1])]
  per = np.asarray(diffusion.epsilon_loss(eps_pred, eps, 1, per_example=True))
  want = float(np.mean(per * (1 - abar) / abar))
  assert float(diffusion.x0_loss(schedule, x, t_frames, eps_pred, z, 1)) == pytest.approx(want, rel=1e-3)


def test_dit_task_x0_loss_of_an_untrained_warp_model_is_the_warps_error():
  """The dit task as configured (experiments/world_model.py:tiny, warp prior, x0 loss): an untrained model's
  clean-latent prediction is the warp itself, so its loss is the warp's mean squared error, at any noise."""
  from broncho_jax import configs
  from broncho_jax.train.tasks.world_model import DiTTask
  cfg = configs.load_config("experiments/world_model.py:tiny")
  cfg.model.latent_shape, cfg.model.warp_prior, cfg.model.loss_space = [16, 22, 4], True, "x0"
  task = DiTTask()
  model = task.build_model(cfg, nnx.Rngs(0))
  z = jax.random.normal(jax.random.key(5), (2, 3, 16, 22, 4))
  actions = jnp.asarray([[Action.RIGHT, Action.FORWARD], [Action.DOWN, Action.DOWN]])
  # jitted (eager dispatch of the DiT's many small ops is the slow part on CPU); the weights are constants
  loss = jax.jit(lambda: task.loss(model, {"latents": z, "actions": actions}, jax.random.key(6), True)[0])()
  want = jnp.mean(jnp.square(warp_prior.warp_latents(z[:, 0], actions, 4.0) - z[:, 1:]))
  assert float(loss) == pytest.approx(float(want), rel=1e-3)
