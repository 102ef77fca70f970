"""Models: shapes, parameter counts, the CPU depthwise conv, BN folding, streaming == full forward, torch parity.

Compiles dominate the runtime, so models are tiny except where the paper size is the point (parameter count
via eval_shape, torch parity of the paper-size transformer head and MBConv block).
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from broncho_jax.actions import NUM_ACTIONS
from broncho_jax.models import efficientnet as E
from broncho_jax.models import policy_step as PS
from broncho_jax.models import torch_import as TI
from broncho_jax.models.layers import BatchNorm, Dense, matmul, quantize_int8
from broncho_jax.models.gnm import GNM, build_policy, gnm_config
from broncho_jax.models.reactive import ActionHead, ReactiveAgent, ReactiveConfig, count_params, reactive_config
from tests.model_helpers import assert_input_dependent, calibrate_bn, randomize_bn
from broncho_jax.constants import FRAME_HW

H, W = FRAME_HW


def _images(seed, shape):
  return jax.random.uniform(jax.random.key(seed), shape, jnp.float32)


# The streaming tests run late fusion with the causal mask and early fusion with the full one, so that together
# they cover both masks; each model and its jitted forward are built once and shared (compiles dominate).
MASK = {"late": "causal", "early": "full"}


@functools.lru_cache(maxsize=None)
def _tiny(fusion):
  model = ReactiveAgent(reactive_config("tiny", fusion=fusion, mask=MASK[fusion]), rngs=nnx.Rngs(0))
  return calibrate_bn(model, _images(7, (4, 2, H, W, 3)), _images(8, (4, H, W, 3)))


@functools.lru_cache(maxsize=None)
def _tiny_forward(fusion):
  graphdef, state = nnx.split(_tiny(fusion))
  return jax.jit(lambda s, o, g: nnx.merge(graphdef, s)(o, g)), state


@functools.lru_cache(maxsize=None)
def _tiny_stream(fusion):
  return PS.stream_params(_tiny(fusion))


def _out_shape(module, *args):
  """Output shape of module(*args) by abstract tracing (no compile), train-mode BN updates included."""
  graphdef, state = nnx.split(module)
  return jax.eval_shape(lambda s, *a: nnx.merge(graphdef, s)(*a), state, *args).shape


def _run(module, *args, method="__call__"):
  graphdef, state = nnx.split(module)
  return jax.jit(lambda s, *a: getattr(nnx.merge(graphdef, s), method)(*a))(state, *args)


# ------------------------------------------------------------------ shapes and sizes

@pytest.mark.parametrize("fusion", ["early", "late"])
@pytest.mark.parametrize("mask", ["full", "causal"])
def test_reactive_shapes_every_fusion_and_mask(fusion, mask):
  model = ReactiveAgent(reactive_config("tiny", fusion=fusion, mask=mask), rngs=nnx.Rngs(0))
  assert _out_shape(model, jnp.zeros((3, 2, H, W, 3)), jnp.zeros((3, H, W, 3))) == (3, NUM_ACTIONS)
  assert model.goal_encoder.stem.kernel.shape[2] == (6 if fusion == "early" else 3)


def test_tiny_forward_runs_and_causal_mask_hides_the_goal_from_observations():
  fwd, state = _tiny_forward("late")
  obs, goal = _images(0, (2, 2, H, W, 3)), _images(1, (2, H, W, 3))
  logits = fwd(state, obs, goal)
  assert logits.shape == (2, NUM_ACTIONS) and bool(jnp.all(jnp.isfinite(logits)))
  head = _tiny("late").head
  tokens = _images(2, (1, 3, 32))
  run = jax.jit(lambda t: head.layers[0](t + head.positions[...], jnp.tril(jnp.ones((3, 3), bool))))
  moved = tokens.at[:, 2].add(1.0)   # the goal token is last: under a causal mask the others cannot see it
  np.testing.assert_allclose(run(tokens)[:, :2], run(moved)[:, :2], atol=1e-6)


def test_configs_round_trip_through_configdict():
  ml_collections = pytest.importorskip("ml_collections")
  cfg = reactive_config("small", fusion="late", padding_size=(224, 224))
  assert ReactiveConfig.from_dict(ml_collections.ConfigDict(cfg.to_dict())) == cfg
  with pytest.raises(ValueError):
    reactive_config("huge")


def test_paper_parameter_count_is_vints_used_count():
  model = nnx.eval_shape(lambda: ReactiveAgent(reactive_config("paper"), rngs=nnx.Rngs(0)))
  n = count_params(model)
  assert abs(n - 22.9e6) < 0.1e6, n       # ViNT's used parameters (29.7M registered, 22.9M run)
  assert count_params(model.obs_encoder) == 4_007_548   # B0 without its classifier
  late = nnx.eval_shape(lambda: ReactiveAgent(reactive_config("paper", fusion="late"), rngs=nnx.Rngs(0)))
  assert n - count_params(late) == 3 * 32 * 9             # only the goal stem's 3 extra input channels differ


def test_padding_modes_give_2x3_and_vints_2x2_maps():
  for size, hw in ((None, (2, 3)), ((224, 224), (2, 2))):
    net = E.EfficientNet(E.EfficientNetConfig(width=0.25, depth=0.25, padding_size=size), rngs=nnx.Rngs(0))
    assert _out_shape(net, jnp.zeros((1, H, W, 3)))[1:3] == hw


def test_gnm_shapes_and_its_history_step_equals_the_forward():
  frames, goal = _images(0, (3, 2, H, W, 3)), _images(1, (2, H, W, 3))
  model = calibrate_bn(GNM(gnm_config("tiny"), rngs=nnx.Rngs(0)), _images(7, (4, 2, H, W, 3)),
                        _images(8, (4, H, W, 3)), seed=1)
  params = PS.stream_params(model)
  state = PS.init_history_state(params, batch_size=2)
  for t in range(3):
    logits, topk, state = PS.history_step(params, state, frames[t], goal, k=2)
  assert logits.shape == (2, NUM_ACTIONS) and topk.shape == (2, 2)
  assert_input_dependent(logits, atol=1e-5)
  np.testing.assert_allclose(logits, _run(model, frames[1:3].swapaxes(0, 1), goal), rtol=1e-4, atol=1e-5)
  gnm6 = nnx.eval_shape(lambda: GNM(gnm_config("paper", context_size=5), rngs=nnx.Rngs(0)))
  assert gnm6.obs_encoder.stem.kernel.shape[2] == 18 and gnm6.goal_encoder.stem.kernel.shape[2] == 21
  vint = nnx.eval_shape(lambda: build_policy("vint", "tiny"))
  assert (vint.cfg.fusion, vint.cfg.mask) == ("early", "full")   # ViNT's public network


# ------------------------------------------------------------------ CPU kernels and folding

@pytest.mark.parametrize("k,stride,hw", [(3, 1, (9, 11)), (5, 2, (9, 12))])
def test_shift_depthwise_equals_grouped_conv_values_and_gradients(k, stride, hw):
  x = _images(0, (2,) + hw + (5,)) - 0.5
  w = _images(1, (k, k, 5)) - 0.5
  pads = (E.same_pads(hw[0], k, stride), E.same_pads(hw[1], k, stride))
  cot = _images(2, (2, -(-hw[0] // stride), -(-hw[1] // stride), 5))

  def value_and_grads(conv):
    f = lambda x, w: conv(x, w, stride, pads)
    return jax.jit(lambda x, w: (f(x, w), jax.grad(lambda x, w: jnp.sum(f(x, w) * cot), argnums=(0, 1))(x, w)))

  (y_ref, g_ref), (y, g) = (value_and_grads(c)(x, w) for c in (E.depthwise_conv_grouped, E.depthwise_conv_shift))
  np.testing.assert_allclose(y, y_ref, atol=1e-5)
  for a, b in zip(g, g_ref):
    np.testing.assert_allclose(a, b, atol=1e-4)


class _StemAndBlock(nnx.Module):

  def __init__(self):
    self.stem = E.ConvBN(3, 8, "full", 3, 2, bn_momentum=0.99, bn_eps=1e-3, rngs=nnx.Rngs(1))
    self.block = E.MBConv(8, 16, 5, 2, 6, 0.0, None, E.EfficientNetConfig(), rngs=nnx.Rngs(0))

  def __call__(self, x):
    return self.block(E.swish(self.stem(x)))


def test_batchnorm_folding_keeps_inference_outputs():
  """On one expanding MBConv block (every ConvBN kind but the stem); the streaming tests below compare a
  folded whole network with the unfolded one as well."""
  net = _StemAndBlock()
  randomize_bn(net, seed=3)
  net.eval()
  folded = E.fold_batchnorm(net)
  assert not any(isinstance(m, BatchNorm) for _, m in nnx.iter_modules(folded))
  x = _images(0, (2, 15, 21, 3))
  np.testing.assert_allclose(_run(folded, x), _run(net, x), rtol=1e-4, atol=1e-5)


def test_int8_matmul_is_within_its_quantisation_error_of_the_float_product():
  """Dynamic int8 (per-row activations, per-output-channel weights) against numpy's float64 product: each
  output may err by at most the two rounding steps, |x| @ |w| / 127 in total; both kernel layouts agree."""
  rng = np.random.default_rng(0)
  x = rng.standard_normal((5, 64)).astype(np.float32)
  w = rng.standard_normal((64, 48)).astype(np.float32)
  exact = x.astype(np.float64) @ w.astype(np.float64)
  bound = np.abs(x).astype(np.float64) @ np.abs(w) / 127.0
  q, scale = quantize_int8(jnp.asarray(w), transposed=False)
  got = np.asarray(matmul(jnp.asarray(x), q, False, scale))
  assert np.all(np.abs(got - exact) <= bound) and np.abs(got - exact).max() < 0.05 * np.abs(exact).max()
  qt, scale_t = quantize_int8(jnp.asarray(w.T), transposed=True)
  np.testing.assert_array_equal(np.asarray(qt), np.asarray(q).T)
  np.testing.assert_allclose(np.asarray(matmul(jnp.asarray(x), qt, True, scale_t)), got, rtol=1e-6, atol=1e-6)
  with pytest.raises(ValueError, match="scale"):
    matmul(jnp.asarray(x), q)


def test_int8_stream_step_tracks_the_float_step_and_leaves_the_backbones_float():
  model = _tiny("late")
  exact, quant = PS.stream_params(model), PS.stream_params(model, int8_dense=True)
  int8 = [p for p, v in nnx.to_flat_state(quant.state) if p[-1] == "kernel" and v.dtype == jnp.int8]
  assert int8 and not any(str(p[0]).endswith("encoder") for p in int8)
  assert {str(p[0]) for p in int8} == {"obs_proj", "goal_proj", "head"}   # every Dense outside the backbones
  frames, goal = _images(0, (2, H, W, 3)), _images(1, (2, H, W, 3))
  outs = []
  for params in (exact, quant):
    state = PS.init_stream_state(params, batch_size=2)
    logits, _, _ = PS.stream_step(params, state, frames, goal, jnp.ones((2,), bool))
    outs.append(np.asarray(logits))
  assert np.abs(outs[1] - outs[0]).max() < 0.05 * np.abs(outs[0]).max()


def test_int8_pointwise_option_quantises_exactly_the_wide_pointwise_convs():
  model = _tiny("early")
  exact = PS.stream_params(model)
  sizes = sorted({int(m.kernel[...].size) for _, m in nnx.iter_modules(exact.model)
                  if isinstance(m, E.ConvBN) and m.kind == "pointwise"})
  cut = sizes[len(sizes) // 2]   # half the widths below the threshold, half at or above it
  quant = PS.stream_params(model, int8_pointwise_min=cut)
  for path, m in nnx.iter_modules(quant.model):
    if isinstance(m, E.ConvBN):
      wide = m.kind == "pointwise" and m.kernel[...].size >= cut
      assert (m.kernel[...].dtype == jnp.int8) == wide, path
      assert (m.kernel_scale is not None) == wide, path
    elif isinstance(m, Dense):
      assert m.kernel[...].dtype == jnp.float32, path   # int8_dense is off: the Dense layers stay float
  frames, goal = _images(0, (2, H, W, 3)), _images(1, (2, H, W, 3))
  outs = []
  for params in (exact, quant):
    logits, _, _ = PS.stream_step(params, PS.init_stream_state(params, 2), frames, goal, jnp.ones((2,), bool))
    outs.append(np.asarray(logits))
  assert 0 < np.abs(outs[1] - outs[0]).max() < 0.05 * np.abs(outs[0]).max()


def test_int8_matvec_with_one_row_equals_the_same_row_in_a_batch():
  """One row takes a padded path (XLA:CPU has no int8 matrix-vector dot); it must give that row's result."""
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.standard_normal((4, 96)).astype(np.float32))
  q, scale = quantize_int8(jnp.asarray(rng.standard_normal((40, 96)).astype(np.float32)), transposed=True)
  batch = np.asarray(matmul(x, q, True, scale))
  for i in range(4):
    np.testing.assert_allclose(np.asarray(matmul(x[i:i + 1], q, True, scale)), batch[i:i + 1], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(matmul(x[i], q, True, scale)), batch[i], rtol=1e-6)


# ------------------------------------------------------------------ streaming step

@pytest.mark.parametrize("fusion", ["late", "early"])
def test_stream_step_equals_full_forward_across_goal_change(fusion):
  fwd, state = _tiny_forward(fusion)   # the unfolded eval model: checks folding and caching together
  params = _tiny_stream(fusion)
  stream = PS.init_stream_state(params, batch_size=2)
  frames = _images(0, (5, 2, H, W, 3))
  goals = [_images(1, (2, H, W, 3)), _images(2, (2, H, W, 3))]
  prev, seen = frames[0], []
  for t in range(5):
    goal = goals[0] if t < 3 else goals[1]   # the subgoal switches at step 3
    changed = jnp.full((2,), t in (0, 3))
    logits, topk, stream = PS.stream_step(params, stream, frames[t], goal, changed, k=3)
    full = fwd(state, jnp.stack([prev, frames[t]], axis=1), goal)
    np.testing.assert_allclose(logits, full, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(topk, np.argsort(-np.asarray(logits), axis=-1)[:, :3])
    prev = frames[t]   # the first step pads the history with the first frame itself
    seen.append(logits)
  assert_input_dependent(seen, atol=1e-4)   # wrong cached frames or goals would show


def test_late_fusion_keeps_the_cached_goal_until_it_changes():
  params = _tiny_stream("late")   # batch 2 and k=3 as above: the same compiled step
  stream = PS.init_stream_state(params, batch_size=2)
  frame, g1, g2 = _images(0, (2, H, W, 3)), _images(1, (2, H, W, 3)), _images(2, (2, H, W, 3))
  yes, no = jnp.ones((2,), bool), jnp.zeros((2,), bool)
  _, _, stream = PS.stream_step(params, stream, frame, g1, yes, k=3)
  stale, _, _ = PS.stream_step(params, stream, frame, g2, no, k=3)   # not flagged: g1's embedding stays
  fresh, _, _ = PS.stream_step(params, stream, frame, g1, no, k=3)
  np.testing.assert_array_equal(stale, fresh)
  only_row0 = jnp.array([True, False])
  switched, topk, _ = PS.stream_step(params, stream, frame, g2, only_row0, k=3)
  assert not np.allclose(switched[0], fresh[0])
  np.testing.assert_array_equal(switched[1], fresh[1])   # a per-row flag: row 1 keeps its goal
  assert topk.shape == (2, 3) and np.all(np.diff(np.take_along_axis(np.asarray(switched), topk, 1)) <= 0)


# ------------------------------------------------------------------ torch import parity

@pytest.fixture(scope="module")
def tref():
  torch = pytest.importorskip("torch", exc_type=ImportError)   # also skip a torch that fails to import
  torch.set_num_threads(1)
  torch.manual_seed(0)
  from broncho_jax.bench import torch_reference
  return torch, torch_reference


@pytest.fixture(scope="module")
def enet(tref):
  """efficientnet_pytorch, the library ViNT's encoders are (`EfficientNet.from_name`); the `torch` extra."""
  return pytest.importorskip("efficientnet_pytorch", exc_type=ImportError)


def _nchw(torch, x):
  return torch.from_numpy(np.asarray(x).transpose(0, 3, 1, 2).copy())


def test_torch_parity_efficientnet_pytorch_b0(tref, enet):
  """efficientnet_pytorch's B0 as `from_name` builds it (random init, no weight download; BN statistics measured,
  as `calibrate_batchnorm` says why) imported into ours: the same feature map and pooled features at our frame
  size, through the library's static 224x224 pads."""
  torch, ref = tref
  x = np.random.default_rng(4).uniform(-1, 1, (2, H, W, 3)).astype(np.float32)
  torch.manual_seed(0)
  tnet = ref.calibrate_batchnorm(enet.EfficientNet.from_name("efficientnet-b0"), _nchw(torch, x))
  ours = E.EfficientNet(E.EfficientNetConfig(padding_size=(224, 224)), rngs=nnx.Rngs(0))
  rep = TI.import_efficientnet(ours, tnet.state_dict())
  assert not rep.unused and {"_fc.weight", "_fc.bias"} <= set(rep.ignored)
  ours.eval()
  with torch.no_grad():
    fmap = tnet.extract_features(_nchw(torch, x))
    pooled = tnet._avg_pooling(fmap).flatten(1).numpy()
  fmap = fmap.numpy().transpose(0, 2, 3, 1)
  assert fmap.shape == (2, 2, 2, 1280)          # the static pads' 2x2 (SAME would give 2x3)
  assert_input_dependent(pooled, atol=1e-4)
  np.testing.assert_allclose(_run(ours, x), fmap, rtol=1e-3, atol=1e-4)
  np.testing.assert_allclose(_run(ours, x, method="features"), pooled, rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("mask", ["full", "causal"])
def test_torch_parity_transformer_head_paper_size(tref, mask):
  torch, ref = tref
  dec = ref.Decoder(512, 3, (256, 128, 64, 32), 4, 4, 2048).eval()
  cls = torch.nn.Linear(32, NUM_ACTIONS)
  sd = {f"decoder.{k}": v for k, v in dec.state_dict().items()}
  sd.update({f"action_predictor.0.{k}": v for k, v in cls.state_dict().items()})
  head = ActionHead(reactive_config("paper", mask=mask), rngs=nnx.Rngs(0))
  head.eval()
  rep = TI.import_action_head(head, sd, strict=True)
  assert not rep.kept_init and any(k.startswith("decoder.sa_layer.") for k in rep.ignored)
  tokens = np.random.default_rng(0).standard_normal((2, 3, 512)).astype(np.float32)
  tmask = torch.nn.Transformer.generate_square_subsequent_mask(3) if mask == "causal" else None
  with torch.no_grad():
    want = cls(dec(torch.from_numpy(tokens), tmask)).numpy()
  np.testing.assert_allclose(_run(head, tokens), want, rtol=1e-4, atol=2e-5)


@pytest.mark.parametrize("cin,cout,k,s,hw", [(24, 40, 5, 2, (15, 21)), (40, 40, 5, 1, (8, 11))])
def test_torch_parity_one_mbconv_block(tref, enet, cin, cout, k, s, hw):
  """One of efficientnet_pytorch's MBConvBlocks (B0's global parameters, static pads for a 56x56 stage)."""
  torch, ref = tref
  _, params = enet.utils.get_model_params("efficientnet-b0", None)
  args = enet.utils.BlockArgs(num_repeat=1, kernel_size=k, stride=s, expand_ratio=6, input_filters=cin,
                              output_filters=cout, se_ratio=0.25, id_skip=True)
  tblock = ref.randomize_batchnorm(enet.model.MBConvBlock(args, params, image_size=56)).eval()
  block = E.MBConv(cin, cout, k, s, 6, 0.0, (56, 56), E.EfficientNetConfig(), rngs=nnx.Rngs(0))
  block.eval()
  TI.import_mbconv(block, tblock.state_dict())
  x = np.random.default_rng(1).standard_normal((2,) + hw + (cin,)).astype(np.float32)
  with torch.no_grad():
    want = tblock(_nchw(torch, x)).numpy().transpose(0, 2, 3, 1)
  np.testing.assert_allclose(_run(block, x), want, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("fusion", ["early", pytest.param("late", marks=pytest.mark.slow)])
def test_torch_parity_whole_vint_network(tref, enet, fusion):
  """The whole ViNT network with efficientnet_pytorch's encoders, as ViNT builds them (`from_name`, 6 input
  channels for the early-fusion goal encoder); paper widths for `early`, a half-width backbone for `late` to
  save time (not a quarter: there the library's first block has no identity skip, ours has, see
  test_bench_policy.py)."""
  torch, ref = tref
  width = 1.0 if fusion == "early" else 0.5
  rng = np.random.default_rng(2)
  obs = rng.uniform(-1, 1, (2, 2, H, W, 3)).astype(np.float32)
  goal = rng.uniform(-1, 1, (2, H, W, 3)).astype(np.float32)
  t_obs = torch.cat([_nchw(torch, obs[:, 0]), _nchw(torch, obs[:, 1])], 1)
  torch.manual_seed(0)    # the random init, whichever tests ran before (some inits barely depend on the input)
  tnet = ref.ViNT(context=1, width=width, late=fusion == "late")
  for name, cin in (("obs_encoder", 3), ("goal_encoder", 3 if fusion == "late" else 6)):
    setattr(tnet, name, enet.EfficientNet.from_name("efficientnet-b0", in_channels=cin, width_coefficient=width))
  tnet = ref.calibrate_batchnorm(tnet, t_obs, _nchw(torch, goal))
  sd = tnet.state_dict()
  cfg = TI.vint_config_from_state_dict(TI.to_numpy(sd), width=width, normalize=False)
  assert (cfg.context_size, cfg.fusion, cfg.padding_size) == (1, fusion, (224, 224))
  model = ReactiveAgent(cfg, rngs=nnx.Rngs(0))
  rep = TI.import_vint(model, sd)
  assert not rep.unused and not rep.kept_init
  assert any(k.startswith("obs_encoder._fc.") for k in rep.ignored)
  model.eval()
  with torch.no_grad():
    want = tnet(t_obs, _nchw(torch, goal)).numpy()
  assert_input_dependent(want, atol=2e-4)
  got = PS.full_forward_logits(PS.stream_params(model), obs, goal)   # folded BN, as the runtime runs it
  np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-4)



def test_torch_parity_gnm(tref):
  torch, ref = tref
  rng = np.random.default_rng(3)
  obs = rng.uniform(-1, 1, (2, 2, H, W, 3)).astype(np.float32)
  goal = rng.uniform(-1, 1, (2, H, W, 3)).astype(np.float32)
  t_obs = torch.cat([_nchw(torch, obs[:, 0]), _nchw(torch, obs[:, 1])], 1)
  tnet = ref.calibrate_batchnorm(ref.GNM(context=1, width=0.5, obs_enc=64, goal_hidden=64, goal_enc=48,
                                         hidden=(32, 16)), t_obs, _nchw(torch, goal))
  sd = tnet.state_dict()
  cfg = TI.gnm_config_from_state_dict(TI.to_numpy(sd), width=0.5, normalize=False)
  model = GNM(cfg, rngs=nnx.Rngs(0))
  rep = TI.import_gnm(model, sd)
  assert not rep.unused and not rep.kept_init
  model.eval()
  with torch.no_grad():
    want = tnet(t_obs, _nchw(torch, goal)).numpy()
  assert_input_dependent(want, atol=1e-4)
  np.testing.assert_allclose(_run(model, obs, goal), want, rtol=1e-3, atol=1e-4)
