"""CycleGAN: network shapes and sizes against the reference implementation, the one-loss gradient split,
the history pool's rule, one training step, and the linear-decay schedule."""
import dataclasses

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from flax import nnx
from scipy import stats

from broncho_jax.models import cyclegan as cg
from broncho_jax.train import optim, state as state_lib
from broncho_jax.train.tasks import cyclegan as cyclegan_task

# Small and odd-sized (37 is not a multiple of 4) so the generator's pad-and-crop path is exercised.
SMALL = cg.CycleGANConfig(ngf=4, ndf=4, n_blocks=1, pool_size=4, height=32, width=37)


def _count(module) -> int:
  return int(sum(x.size for x in jax.tree.leaves(nnx.state(module, nnx.Param))))


def test_paper_networks_have_the_reference_parameter_counts():
  # pytorch-CycleGAN-and-pix2pix prints these for resnet_9blocks / resnet_6blocks (ngf 64) and basic D (ndf 64).
  cfg = cg.cyclegan_config("paper")
  assert _count(cg.ResnetGenerator(cfg, rngs=nnx.Rngs(0))) == 11_378_179
  assert _count(cg.ResnetGenerator(dataclasses.replace(cfg, n_blocks=6), rngs=nnx.Rngs(0))) == 7_837_699
  assert _count(cg.PatchDiscriminator(cfg, rngs=nnx.Rngs(0))) == 2_764_737


@pytest.mark.parametrize("upsample", ["transpose", "resize"])
def test_generator_keeps_odd_shapes_and_range(upsample):
  g = cg.ResnetGenerator(dataclasses.replace(SMALL, upsample=upsample), rngs=nnx.Rngs(0))
  x = jax.random.uniform(jax.random.key(0), (2, 32, 37, 3), minval=-1, maxval=1)
  y = nnx.jit(lambda g, x: g(x))(g, x)
  assert y.shape == (2, 32, 37, 3) and y.dtype == jnp.float32
  assert float(jnp.abs(y).max()) <= 1.0


def test_resize_upsampling_has_no_checkerboard_on_a_constant_map():
  """Nearest x2 + reflection-padded conv maps a constant input to a constant output; a stride-2 transposed
  3x3 conv does not (its kernel taps overlap unevenly: the checkerboard of Odena et al. 2016)."""
  x = jnp.ones((1, 8, 8, 4))
  resize = cg.ResizeConv(4, 2, rngs=nnx.Rngs(0))(x)
  transpose = cg.UpConv(4, 2, rngs=nnx.Rngs(0))(x)
  assert resize.shape == transpose.shape == (1, 16, 16, 2)
  assert float(jnp.ptp(resize[0, :, :, 0])) < 1e-6
  assert float(jnp.ptp(transpose[0, 2:-2, 2:-2, 0])) > 1e-3   # interior: not a border effect
  with pytest.raises(ValueError, match="upsample"):
    cg.CycleGANConfig.from_dict({"upsample": "bilinear"})


def test_patch_discriminator_is_70x70_with_30x30_output_at_256(monkeypatch):
  d = cg.PatchDiscriminator(SMALL, rngs=nnx.Rngs(0))
  x = jnp.zeros((1, 256, 256, 3))
  assert d(x).shape == (1, 30, 30, 1)  # the reference's basic D on 256x256 inputs
  # Receptive field of the conv stack: the input pixels one output patch depends on span 70x70. (Instance
  # norm's image-wide statistics touch every pixel, so it is switched off for this geometric check.)
  monkeypatch.setattr(cg, "instance_norm", lambda x: x)
  grad = nnx.jit(lambda d, x: jax.grad(lambda img: d(img)[0, 15, 15, 0])(x))(d, jax.random.normal(jax.random.key(1), (1, 256, 256, 3)))
  rows, cols = np.nonzero(np.abs(np.asarray(grad[0])).sum(-1))
  assert rows.max() - rows.min() + 1 == 70 and cols.max() - cols.min() + 1 == 70


def _split_model(seed=0):
  model = cg.CycleGAN(SMALL, rngs=nnx.Rngs(seed))
  return nnx.split(model, nnx.Param, ...)


def _batch(seed=0, b=2):
  rng = np.random.default_rng(seed)
  real = rng.integers(0, 256, (b, 32, 37, 3), dtype=np.uint8)
  virtual = rng.integers(0, 256, (b, 32, 37, 3), dtype=np.uint8)
  return jnp.asarray(real), jnp.asarray(virtual)


def test_one_gradient_gives_each_network_its_own_loss_gradient():
  graphdef, params, rest = _split_model()
  real, virtual = _batch()
  key = jax.random.key(3)

  def total(p):
    return cg.cyclegan_loss(nnx.merge(graphdef, p, jax.tree.map(lambda x: x, rest)), real, virtual, key)[0]

  def g_only(p):
    m = nnx.merge(graphdef, p, jax.tree.map(lambda x: x, rest))
    return cg.generator_loss(m, cg.to_signed(real), cg.to_signed(virtual))[0]

  def shown_fakes(p):
    # What the discriminators are shown: this batch's fakes through the (empty, so pass-through) pools.
    m = nnx.merge(graphdef, p, jax.tree.map(lambda x: x, rest))
    _, fake_v, fake_r, _ = cg.generator_loss(m, cg.to_signed(real), cg.to_signed(virtual))
    k_r, k_v = jax.random.split(key)
    return (cg.pool_query(rest["pool_r"]["images"].value, rest["pool_r"]["count"].value, fake_r, k_r, 4)[0],
            cg.pool_query(rest["pool_v"]["images"].value, rest["pool_v"]["count"].value, fake_v, k_v, 4)[0])

  def d_only(p, shown):
    m = nnx.merge(graphdef, p, jax.tree.map(lambda x: x, rest))
    return cg.discriminator_loss(m, cg.to_signed(real), cg.to_signed(virtual), *shown)[0]

  # jitted: eager autodiff would run (and compile) every primitive on its own
  shown = jax.jit(shown_fakes)(params)
  g_tot, g_g, g_d = jax.jit(lambda p, sh: (jax.grad(total)(p), jax.grad(g_only)(p), jax.grad(d_only)(p, sh)))(
      params, shown)
  for net, ref in (("g_rv", g_g), ("g_vr", g_g), ("d_r", g_d), ("d_v", g_d)):
    a, b = jax.tree.leaves(g_tot[net]), jax.tree.leaves(ref[net])
    assert max(float(jnp.abs(x).max()) for x in b) > 0  # a real gradient, not two zeros
    np.testing.assert_allclose(np.concatenate([np.ravel(x) for x in a]), np.concatenate([np.ravel(x) for x in b]),
                               rtol=1e-4, atol=1e-6, err_msg=net)
  # Without the stop_gradient the generator loss would push the discriminators toward calling fakes real.
  assert all(float(jnp.abs(x).max()) == 0 for x in jax.tree.leaves(g_g["d_r"]))


def _ref_images(n, start=0):
  return jnp.arange(start, start + n, dtype=jnp.float32)[:, None, None, None] * jnp.ones((n, 2, 2, 3))


def test_history_pool_fills_first_then_returns_new_images():
  query = jax.jit(cg.pool_query, static_argnums=4)
  pool, count = jnp.zeros((4, 2, 2, 3)), jnp.zeros((), jnp.int32)
  out, pool, count = query(pool, count, _ref_images(3, 1), jax.random.key(0), 4)
  np.testing.assert_array_equal(out, _ref_images(3, 1))   # filling: the new images themselves
  assert int(count) == 3
  np.testing.assert_array_equal(pool[:3], _ref_images(3, 1))
  out, pool, count = query(pool, count, _ref_images(1, 10), jax.random.key(1), 4)
  np.testing.assert_array_equal(out, _ref_images(1, 10))
  assert int(count) == 4 and float(pool[3, 0, 0, 0]) == 10.0


def test_history_pool_swaps_half_the_time_uniformly_once_full():
  size, n = 5, 4000
  pool0 = _ref_images(size, 100)
  new = _ref_images(n, 1000)
  out, pool, count = jax.jit(cg.pool_query, static_argnums=4)(pool0, jnp.int32(size), new, jax.random.key(7), size)
  out, pool = np.asarray(out[:, 0, 0, 0]), np.asarray(pool[:, 0, 0, 0])
  ids = np.asarray(new[:, 0, 0, 0])
  swapped = out != ids
  assert int(count) == size
  # Each returned image is the new one or one that sat in the pool (initially, or stored by a swap), and a
  # swap stores the new image in that one's slot; replaying that reproduces the final pool slot for slot.
  replay, slots = np.array(pool0[:, 0, 0, 0]), []
  for i in np.flatnonzero(swapped):
    (j,) = np.flatnonzero(replay == out[i])
    replay[j] = ids[i]
    slots.append(j)
  np.testing.assert_array_equal(replay, pool)
  # p = 0.5 (binomial test), slots drawn uniformly (chi-square test).
  assert stats.binomtest(int(swapped.sum()), n, 0.5).pvalue > 1e-3
  assert stats.chisquare(np.bincount(slots, minlength=size)).pvalue > 1e-3


def test_history_pool_is_carried_by_the_train_step_and_one_step_lowers_the_cycle_loss():
  task = cyclegan_task.CycleGANTask()
  config = ml_collections.ConfigDict({"model": dataclasses.asdict(SMALL)})
  tx = optax.adam(2e-3, b1=0.5)
  graphdef, st = state_lib.init_state(task, config, tx, seed=0)
  step = jax.jit(state_lib.make_train_step(task, graphdef, tx))
  real, virtual = _batch(5, b=2)
  batch = {"real": real, "virtual": virtual}
  st1, m0 = step(st, batch)
  assert int(st1.model_state["pool_r"]["count"].value) == 2 and int(st1.model_state["pool_v"]["count"].value) == 2
  _, m1 = step(st1, batch)
  cycle = lambda m: float(m["cycle_r"] + m["cycle_v"])  # noqa: E731
  assert cycle(m1) < cycle(m0)
  assert np.isfinite(float(m1["loss"])) and float(m1["loss"]) == pytest.approx(
      float(m1["loss_g"] + m1["loss_d"]), rel=1e-6)


def test_linear_decay_schedule_holds_then_decays_to_zero():
  cfg = ml_collections.ConfigDict({"lr": 2e-4, "total_steps": 200, "schedule": "linear_decay"})
  sched = optim.schedule(cfg)
  lrs = np.asarray([float(sched(i)) for i in range(201)])
  np.testing.assert_allclose(lrs[:101], 2e-4, rtol=1e-6)
  np.testing.assert_allclose(lrs[100:], np.interp(np.arange(100, 201), [100, 200], [2e-4, 0.0]), atol=1e-9)
  with pytest.raises(ValueError, match="decay_start_frac"):
    optim.schedule(ml_collections.ConfigDict({"lr": 1.0, "total_steps": 10, "schedule": "linear_decay",
                                              "decay_start_frac": 1.0}))


def test_config_file_builds_every_variant():
  from broncho_jax import configs
  for variant in ("paper", "small", "tiny"):
    c = configs.load_config(f"experiments/cyclegan.py:{variant},data_dir=/nonexistent")
    assert c.task == "cyclegan" and c.opt.b1 == 0.5 and c.opt.schedule == "linear_decay"
    cg.CycleGANConfig.from_dict(c.model.to_dict())
  with pytest.raises(ValueError, match="unknown CycleGAN config keys"):
    cg.CycleGANConfig.from_dict({"ngf": 4, "bogus": 1})
  # virtual=explore: virtual views rendered at the exploration poses, the same dataset as the real frames.
  c = configs.load_config("experiments/cyclegan.py:small,data_dir=/d,virtual=explore")
  assert [v["path"] for v in c.input.virtual] == [c.input.real[0]["path"]]
  assert c.input.virtual[0]["render"] == "virtual" and c.input.virtual[0]["field"] == "pre/pose"
  with pytest.raises(ValueError, match="virtual"):
    configs.load_config("experiments/cyclegan.py:small,virtual=both")
