"""World-model DiT (tiny config): shapes, adaLN-Zero, causal frame-level conditioning, constant positions, VAE."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from broncho_jax.models import diffusion
from broncho_jax.actions import NUM_ACTIONS
from broncho_jax.models import dit, vae

B, F = 2, 4


@pytest.fixture(scope="module")
def tiny():
  model = dit.DiT(dit.dit_config("tiny", max_frames=F), rngs=nnx.Rngs(0))
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  return model, graphdef, params, rest


@pytest.fixture(scope="module")
def forward(tiny):
  _, graphdef, _, rest = tiny
  return jax.jit(lambda params, z, t, a: dit.apply(nnx.merge(graphdef, params, rest), z, t, a))


def _inputs(seed=0, cfg=dit.dit_config("tiny")):
  rng = np.random.default_rng(seed)
  z = jnp.asarray(rng.normal(size=(B, F) + cfg.latent_shape), jnp.float32)
  t = jnp.asarray(np.concatenate([np.zeros((B, 1)), rng.integers(0, 1000, (B, 1)).repeat(F - 1, 1)], 1), jnp.int32)
  a = jnp.asarray(rng.integers(0, NUM_ACTIONS, (B, F - 1)), jnp.int32)
  return z, t, a


def _randomised(params, seed=1):
  """Every parameter redrawn (zero-initialised ones included), so conditioning paths carry signal."""
  leaves, tree = jax.tree.flatten(params)
  keys = jax.random.split(jax.random.key(seed), len(leaves))
  return jax.tree.unflatten(tree, [0.2 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])


def test_output_shape_and_adaln_zero_output_is_exactly_zero_at_init(tiny, forward):
  _, _, params, _ = tiny
  z, t, a = _inputs()
  out = forward(params, z, t, a)
  assert out.shape == z.shape and out.dtype == jnp.float32
  assert np.all(np.asarray(out) == 0.0)
  flat = nnx.to_flat_state(params)
  zero = [path for path, v in flat if path[-2] in ("ada", "final_ada", "final") or path[0] == "final"]
  assert zero and all(np.all(np.asarray(v[...]) == 0) for path, v in flat if path in zero)


def test_positional_embeddings_are_constants_not_parameters(tiny):
  _, _, params, rest = tiny
  names = ["/".join(map(str, p)) for p, _ in nnx.to_flat_state(params)] + \
          ["/".join(map(str, p)) for p, _ in nnx.to_flat_state(rest)]
  assert not any("pos" in n for n in names), names
  pos = dit.sincos_2d(32, 8, 11)
  assert pos.shape == (88, 32) and len(np.unique(pos.round(6), axis=0)) == 88   # every patch distinct


def test_temporal_attention_is_causal_and_actions_condition_their_frame(tiny, forward):
  _, _, params, _ = tiny
  p = _randomised(params)
  z, t, a = _inputs(2)
  base = np.asarray(forward(p, z, t, a))
  changed = np.asarray(forward(p, z, t, a.at[:, 1].set((a[:, 1] + 1) % NUM_ACTIONS)))  # frame 2's action
  np.testing.assert_array_equal(changed[:, :2], base[:, :2])      # frames before it cannot see it
  assert not np.allclose(changed[:, 2:], base[:, 2:])
  z2 = z.at[:, 3].add(1.0)                                         # the last frame's latent
  np.testing.assert_array_equal(np.asarray(forward(p, z2, t, a))[:, :3], base[:, :3])


def test_full_temporal_attention_lets_earlier_frames_see_later_ones():
  cfg = dit.DiTConfig(latent_shape=(4, 4, 2), patch=2, dim=16, depth=2, heads=2, max_frames=F,
                      temporal_causal=False)
  model = dit.DiT(cfg, rngs=nnx.Rngs(0))
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  p = _randomised(params)
  z, t, a = _inputs(3, cfg)
  run = jax.jit(lambda z: dit.apply(nnx.merge(graphdef, p, rest), z, t, a))
  assert not np.allclose(np.asarray(run(z.at[:, 3].add(1.0)))[:, 0], np.asarray(run(z))[:, 0])


def test_patchify_roundtrip_and_frame_actions(tiny):
  model = tiny[0]
  z, _, a = _inputs(4)
  tokens = model.patchify(z)
  assert tokens.shape == (B, F, 8 * 11, 2 * 2 * 4)
  np.testing.assert_array_equal(np.asarray(model.unpatchify(tokens)), np.asarray(z))
  fa = np.asarray(dit.frame_actions(a, F))
  assert (fa[:, 0] == dit.NO_ACTION).all() and (fa[:, 1:] == np.asarray(a)).all()


def test_timestep_embedding_is_cos_then_sin():
  emb = np.asarray(dit.timestep_embedding(jnp.asarray([0.0, 7.0])))
  assert emb.shape == (2, dit.TIMESTEP_DIM)
  np.testing.assert_allclose(emb[0], np.r_[np.ones(128), np.zeros(128)])
  np.testing.assert_allclose(emb[1, 0], np.cos(7.0), rtol=1e-6)
  np.testing.assert_allclose(emb[1, 128], np.sin(7.0), rtol=1e-6)


def test_ddim_rollout_with_the_dit_keeps_context_and_is_deterministic(tiny):
  _, graphdef, params, rest = tiny
  fn = dit.make_model_fn(graphdef, _randomised(params), rest)
  z, _, a = _inputs(5)
  s = diffusion.linear_schedule(50)
  run = jax.jit(lambda k: diffusion.ddim_sample(fn, z[:, :1], a, k, s, n_future=F - 1, steps=3))
  x1, x2 = run(jax.random.key(0)), run(jax.random.key(0))
  np.testing.assert_array_equal(np.asarray(x1), np.asarray(x2))
  np.testing.assert_array_equal(np.asarray(x1[:, :1]), np.asarray(z[:, :1]))
  assert np.isfinite(np.asarray(x1)).all()


def test_bad_configs_and_inputs_are_named(tiny, forward):
  with pytest.raises(ValueError, match="patches"):
    dit.DiTConfig(latent_shape=(8, 11, 4), patch=2).validate()
  with pytest.raises(ValueError, match="heads"):
    dit.DiTConfig(dim=30, heads=4).validate()
  z, t, a = _inputs()
  with pytest.raises(ValueError, match="latents"):
    forward(tiny[2], z[..., :2], t, a)


def test_vae_shapes_padding_and_standardised_latents():
  cfg = vae.vae_config("tiny")
  assert cfg.padded_width == 88 and cfg.latent_shape == (16, 22, 4)
  model = vae.VAE(cfg, rngs=nnx.Rngs(0))
  x = jnp.asarray(np.random.default_rng(0).uniform(size=(2, 64, 85, 3)), jnp.float32)
  z = model.encode(x)
  assert z.shape == (2, 16, 22, 4)
  out = model.decode(z)
  assert out.shape == (2, 64, 85, 3) and float(out.min()) >= 0.0 and float(out.max()) <= 1.0
  with pytest.raises(ValueError, match="64, 85, 3"):
    model.encode(x[:, :, :84])
  with pytest.raises(ValueError, match="groups"):
    vae.VAEConfig(channels=(6, 8), groups=4).validate()


def test_psnr_matches_scikit_image():
  from skimage.metrics import peak_signal_noise_ratio
  rng = np.random.default_rng(0)
  a, b = rng.uniform(size=(1, 8, 9, 3)), rng.uniform(size=(1, 8, 9, 3))
  want = peak_signal_noise_ratio(a[0], b[0], data_range=1.0)
  assert float(vae.psnr(jnp.asarray(a), jnp.asarray(b))[0]) == pytest.approx(want, rel=1e-5)
