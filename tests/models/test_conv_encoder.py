"""The CPU variant's conv encoder: a plain convolution reference, the flattened map's size, and the streaming
step (BatchNorm folded, history and goal cached) equal to the full forward, as for the B0 agent."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from broncho_jax.constants import FRAME_HW
from broncho_jax.models import policy_step as PS
from broncho_jax.models.conv_encoder import ConvEncoder
from broncho_jax.models.reactive import ReactiveAgent, reactive_config
from tests.model_helpers import assert_input_dependent, calibrate_bn

H, W = FRAME_HW


def _images(seed, shape):
  return jax.random.uniform(jax.random.key(seed), shape, jnp.float32)


def test_encoder_matches_a_scipy_correlation_and_flattens_the_map_in_row_major_order():
  from scipy.signal import correlate
  enc = ConvEncoder(3, (4,), (2,), hw=(9, 12), rngs=nnx.Rngs(0))
  enc.eval()
  layer = enc.layers[0]
  layer.fold_batchnorm()   # a conv with a bias: the reference below is the same arithmetic
  x = np.asarray(_images(0, (1, 9, 12, 3)))
  k, b = np.asarray(layer.kernel[...]), np.asarray(layer.bias[...])
  # SAME padding (TF/XLA): the total pad makes ceil(n / s) outputs, its odd extra row/column goes at the end.
  pad_h = max((-(-9 // 2) - 1) * 2 + 3 - 9, 0)
  pad_w = max((-(-12 // 2) - 1) * 2 + 3 - 12, 0)
  xp = np.pad(x[0], ((pad_h // 2, pad_h - pad_h // 2), (pad_w // 2, pad_w - pad_w // 2), (0, 0)))
  ref = np.stack([sum(correlate(xp[..., c], k[..., c, o], mode="valid") for c in range(3))
                  for o in range(4)], axis=-1)[::2, ::2] + b
  ref = np.maximum(ref, 0.0)
  np.testing.assert_allclose(np.asarray(enc(jnp.asarray(x)))[0], ref, rtol=1e-5, atol=1e-5)
  assert enc.map_hw == ref.shape[:2] == (5, 6)
  np.testing.assert_allclose(np.asarray(enc.features(jnp.asarray(x)))[0], ref.reshape(-1), rtol=1e-5, atol=1e-5)


def test_the_cpu_variant_keeps_the_lumen_position_and_refuses_other_frame_sizes():
  cfg = reactive_config("cpu")
  enc = ConvEncoder(3, cfg.cnn_channels, cfg.cnn_strides, rngs=nnx.Rngs(0))
  assert enc.map_hw == (4, 6) and enc.out_channels == 4 * 6 * cfg.cnn_channels[-1]
  enc.eval()
  frame = np.full((1, H, W, 3), 0.8, np.float32)
  left, right = frame.copy(), frame.copy()
  left[:, 24:40, 8:24], right[:, 24:40, 61:77] = 0.05, 0.05   # a dark lumen left or right of centre
  fl, fr = (np.asarray(enc.features(jnp.asarray(f))) for f in (left, right))
  pooled = lambda f: f.reshape(4, 6, -1).mean(axis=(0, 1))
  # Averaged over the map, the two views look nearly alike; flattened, they are far apart.
  assert np.abs(fl - fr).max() > 10 * np.abs(pooled(fl) - pooled(fr)).max()
  with pytest.raises(ValueError, match="feature map"):
    enc.features(jnp.zeros((1, 32, 48, 3)))


def test_cpu_variant_stream_step_equals_full_forward_with_batchnorm_folded():
  cfg = reactive_config("tiny_cpu")
  model = ReactiveAgent(cfg, rngs=nnx.Rngs(0))
  obs, goal = _images(0, (2, 2, H, W, 3)), _images(1, (2, H, W, 3))
  model = calibrate_bn(model, obs, goal)   # non-trivial running statistics: folding must use them
  graphdef, state = nnx.split(model)
  full = jax.jit(lambda s, o, g: nnx.merge(graphdef, s)(o, g))
  params = PS.stream_params(model)
  stream = PS.init_stream_state(params, batch_size=2)
  frames = _images(2, (3, 2, H, W, 3))
  prev, seen = frames[0], []
  for t in range(3):
    logits, _, stream = PS.stream_step(params, stream, frames[t], goal, jnp.full((2,), t == 0), k=3)
    np.testing.assert_allclose(logits, full(state, jnp.stack([prev, frames[t]], axis=1), goal),
                               rtol=1e-4, atol=1e-5)
    prev = frames[t]
    seen.append(logits)
  assert_input_dependent(seen, atol=1e-4)


@pytest.mark.parametrize("stride,hw,cin", [(1, (7, 9), 3), (2, (9, 12), 5), (2, (16, 22), 4), (3, (10, 13), 2),
                                           (4, (17, 22), 6), (4, (64, 85), 3), (5, (11, 9), 2)])
def test_im2col_conv_equals_lax_conv_values_and_gradients(stride, hw, cin):
  from broncho_jax.models.efficientnet import same_pads
  from broncho_jax.models.layers import conv_im2col
  x = _images(0, (2,) + hw + (cin,)) - 0.5
  k = jax.random.normal(jax.random.key(1), (3, 3, cin, 4))
  pads = (same_pads(hw[0], 3, stride), same_pads(hw[1], 3, stride))
  lax_conv = lambda x, k: jax.lax.conv_general_dilated(x, k, (stride, stride), pads,
                                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))
  im2col = lambda x, k: conv_im2col(x, k, stride, pads)
  dy = jax.random.normal(jax.random.key(2), lax_conv(x, k).shape)   # a random cotangent: every output counts
  grads = lambda conv: jax.grad(lambda x, k: jnp.sum(conv(x, k) * dy), argnums=(0, 1))(x, k)
  np.testing.assert_allclose(im2col(x, k), lax_conv(x, k), rtol=1e-5, atol=1e-5)
  for a, b in zip(grads(im2col), grads(lax_conv)):   # (dx, dk)
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_im2col_encoder_has_the_lax_encoders_parameters_and_outputs_in_training():
  cfg = reactive_config("cpu")
  encs = {c: ConvEncoder(6, cfg.cnn_channels, cfg.cnn_strides, conv=c, rngs=nnx.Rngs(0)) for c in ("lax", "im2col")}
  trees = {c: nnx.state(e) for c, e in encs.items()}
  # Same paths, shapes and initial values: a run directory or bundle written by either loads into the other.
  assert jax.tree.structure(trees["lax"]) == jax.tree.structure(trees["im2col"])
  for a, b in zip(jax.tree.leaves(trees["lax"]), jax.tree.leaves(trees["im2col"])):
    np.testing.assert_array_equal(a, b)
  x = _images(3, (4, H, W, 6))

  def loss_and_grads(enc):
    graphdef, params, rest = nnx.split(enc, nnx.Param, ...)
    def loss(p):
      model = nnx.merge(graphdef, p, jax.tree.map(lambda v: v, rest))   # BN stats update in this trace
      return jnp.sum(jnp.sin(model.features(x)))   # BatchNorm in training mode: batch statistics
    return jax.value_and_grad(loss)(params)

  (l_ref, g_ref), (l, g) = loss_and_grads(encs["lax"]), loss_and_grads(encs["im2col"])
  np.testing.assert_allclose(l, l_ref, rtol=1e-4)
  for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
    np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4 * float(jnp.abs(b).max()))


@pytest.mark.parametrize("backend,expected", [("cpu", "im2col"), ("gpu", "lax"), ("tpu", "lax")])
def test_cnn_encoder_picks_im2col_on_cpu_only_and_b0_stem_keeps_xla_conv(monkeypatch, backend, expected):
  from broncho_jax.models import efficientnet as E
  monkeypatch.setattr(E, "_backend", lambda: backend)
  enc = ConvEncoder(3, (4,), (2,), hw=(9, 12), rngs=nnx.Rngs(0))
  assert enc.layers[0].full_conv == expected
  stem = E.ConvBN(3, 4, "full", 3, 2, bn_momentum=0.99, bn_eps=1e-3, rngs=nnx.Rngs(0))   # as B0 builds it
  assert stem.full_conv == "lax"
  with pytest.raises(ValueError, match="full_conv"):
    E.resolve_full_conv("winograd")
