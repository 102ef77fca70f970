"""Mixed precision (`model.dtype=bfloat16`) for every model family, and `depthwise="auto"`.

bfloat16 runs mean: every dot and convolution of the train step (forward and backward) takes bfloat16
operands, while parameters, their gradients and the optimizer state stay float32. The jaxpr of the shared
trainer's step is read for the first claim (tracing only, nothing compiles), its output shapes for the second;
a short tiny-reactive run checks that bfloat16 learns like float32 (the tolerance is argued at the test).
"""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from broncho_jax import configs
from broncho_jax.models import efficientnet as E
from broncho_jax.train import state as state_lib, tasks

H, W = 64, 85
MATH = ("dot_general", "conv_general_dilated")


def _sub_jaxprs(value):
  if hasattr(value, "jaxpr") and hasattr(value, "consts"):   # ClosedJaxpr
    yield value.jaxpr
  elif hasattr(value, "eqns"):                                # Jaxpr
    yield value
  elif isinstance(value, (tuple, list)):
    for v in value:
      yield from _sub_jaxprs(v)


def math_dtypes(jaxpr) -> list[tuple[str, tuple]]:
  """(primitive, operand dtypes as the math sees them) of every dot and convolution in a jaxpr, nested jaxprs included."""
  out = []
  for eqn in jaxpr.eqns:
    if eqn.primitive.name in MATH:
      dtypes = {str(v.aval.dtype) for v in eqn.invars}
      # jax.nn.dot_product_attention's backward multiplies its float32 softmax gradient with a bfloat16 operand
      # under the BF16_BF16_F32 dot algorithm: bfloat16 inputs, float32 accumulation, i.e. bfloat16 math.
      if "BF16_BF16" in str(eqn.params.get("precision")):
        dtypes = {"bfloat16"}
      out.append((eqn.primitive.name, tuple(sorted(dtypes))))
    for value in eqn.params.values():
      for sub in _sub_jaxprs(value):
        out += math_dtypes(sub)
  return out


def _config(task: str, dtype: str):
  spec = {"reactive": "reactive.py:tiny", "gnm": "gnm.py:tiny", "vae": "vae.py:tiny", "dit": "world_model.py:tiny",
          "cyclegan": "cyclegan.py:tiny"}[task]
  cfg = configs.load_config(configs.experiment_spec(*spec.split(":")))
  cfg.model.dtype = dtype
  if task == "dit":
    cfg.model.latent_shape = [16, 22, 4]   # the tiny VAE's latent: no VAE run needed to build the DiT
  return cfg


def _batch(task: str, cfg, b: int = 2) -> dict:
  rng = np.random.default_rng(0)
  img = lambda *s: rng.integers(0, 256, s + (H, W, 3), dtype=np.uint8)  # noqa: E731
  if task in ("reactive", "gnm"):
    action = rng.integers(0, 7, b).astype(np.int32)
    return {"obs": img(b, int(cfg.model.context_size) + 1), "goal": img(b), "action": action,
            "acceptable": np.eye(7, dtype=bool)[action]}
  if task == "vae":
    return {"obs": img(b, 1)}
  if task == "dit":
    k = int(cfg.input.horizon)
    frames = int(cfg.input.context) + 1 + k
    return {"latents": rng.standard_normal((b, frames, 16, 22, 4)).astype(np.float32),
            "actions": rng.integers(0, 7, (b, k)).astype(np.int32)}
  return {"real": img(b), "virtual": img(b)}


def _step(task_name: str, dtype: str):
  task = tasks.get_task(task_name)
  cfg = _config(task_name, dtype)
  tx = optax.adamw(1e-3)
  graphdef, st = state_lib.init_state(task, cfg, tx, seed=0)
  return state_lib.make_train_step(task, graphdef, tx), st, _batch(task_name, cfg)


@pytest.mark.parametrize("task_name", ["reactive", "gnm", "vae", "dit", "cyclegan"])
def test_bfloat16_computes_in_bfloat16_with_float32_params_and_optimizer_state(task_name):
  step, st, batch = _step(task_name, "bfloat16")
  ops = math_dtypes(jax.make_jaxpr(step)(st, batch).jaxpr)
  assert ops, "no dot or convolution found: the walk missed the model"
  not_bf16 = [op for op in ops if set(op[1]) != {"bfloat16"}]
  assert not not_bf16, f"{len(not_bf16)} of {len(ops)} dots/convs not in bfloat16: {not_bf16[:5]}"
  new, metrics = jax.eval_shape(step, st, batch)
  floats = lambda tree: {str(x.dtype) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)}  # noqa: E731
  assert floats(new.params) == {"float32"}
  assert floats(new.opt_state) == {"float32"}
  assert metrics["loss"].dtype == jnp.float32


def test_float32_models_do_no_bfloat16_math():
  """The default stays float32 everywhere (the casts are no-ops): one family is enough to show the switch."""
  step, st, batch = _step("reactive", "float32")
  ops = math_dtypes(jax.make_jaxpr(step)(st, batch).jaxpr)
  assert ops and all(set(op[1]) == {"float32"} for op in ops)


# A bfloat16 step rounds every activation to 8 mantissa bits (relative error ~2^-9 per value), so two runs from
# the same initialisation drift apart a little each step; on a batch the network memorises, the loss curves
# still fall together. Measured here: in 20 AdamW steps (lr 1e-3, batch 8) the float32 loss fell 1.952 -> 1.159
# and the bfloat16 one 1.953 -> 1.141 (0.018 apart). The bound, 0.05 absolute + 5% of the float32 loss (~0.11),
# is far tighter than the ~0.8 the loss falls by and several times the drift; a broken cast (statistics or the
# softmax in bfloat16 overflowing, a layer cut off from its gradient) stalls or diverges, well outside it.
# Slow only because XLA:CPU compiles the bfloat16 step for ~2.5 minutes on this shared 2-core machine.
BF16_STEPS, BF16_ATOL, BF16_RTOL = 20, 0.05, 0.05


def _tiny_run(dtype: str) -> list[float]:
  step, st, batch = _step("reactive", dtype)
  batch = _batch("reactive", _config("reactive", dtype), b=8)
  step = jax.jit(step, donate_argnums=0)
  losses = []
  for _ in range(BF16_STEPS):
    st, m = step(st, batch)
    losses.append(float(m["loss"]))
  return losses


@pytest.mark.slow
def test_tiny_bfloat16_run_reaches_the_float32_loss():
  f32, bf16 = _tiny_run("float32"), _tiny_run("bfloat16")
  print(f"tiny reactive, {BF16_STEPS} steps: float32 {f32[0]:.4f} -> {f32[-1]:.4f}, "
        f"bfloat16 {bf16[0]:.4f} -> {bf16[-1]:.4f}")
  assert np.isfinite(bf16).all()
  assert f32[-1] < f32[0] - 0.4, "the float32 run did not learn: the comparison would mean nothing"
  assert abs(bf16[-1] - f32[-1]) <= BF16_ATOL + BF16_RTOL * f32[-1], (f32[-1], bf16[-1])


# ------------------------------------------------------------------------------ depthwise="auto"

@pytest.mark.parametrize("backend,expected", [("cpu", "shift"), ("gpu", "grouped"), ("tpu", "grouped")])
def test_auto_depthwise_resolves_per_backend(monkeypatch, backend, expected):
  monkeypatch.setattr(E, "_backend", lambda: backend)
  assert E.resolve_depthwise("auto") == expected
  assert E.resolve_depthwise("shift") == "shift" and E.resolve_depthwise("grouped") == "grouped"
  conv = E.ConvBN(8, 8, "depthwise", 3, 1, bn_momentum=0.9, bn_eps=1e-3, depthwise="auto",
                  rngs=nnx.Rngs(0))
  assert conv.depthwise == expected   # fixed when the model is built
  with pytest.raises(ValueError, match="depthwise"):
    E.resolve_depthwise("fft")


def test_shift_and_grouped_blocks_agree_in_values_and_gradients():
  """The model-level counterpart of test_models' conv test: one MBConv block (expansion, a strided 5x5
  depthwise conv, squeeze-excite, BatchNorm in training mode) built both ways from one seed."""
  x = jnp.asarray(np.random.default_rng(0).random((2, 9, 12, 8), np.float32))
  outs = []
  for depthwise in ("shift", "grouped"):
    block = E.MBConv(8, 16, 5, 2, 6, 0.0, None, E.EfficientNetConfig(depthwise=depthwise), rngs=nnx.Rngs(0))
    graphdef, params, rest = nnx.split(block, nnx.Param, ...)
    # BatchNorm updates its statistics: they enter as an argument, copied inside the trace (as state.py does).
    f = lambda p, x, r: jnp.sum(jnp.sin(nnx.merge(graphdef, p, jax.tree.map(lambda a: a, r))(x)))  # noqa: E731
    outs.append(jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(params, x, rest))
  (v_shift, g_shift), (v_grouped, g_grouped) = outs
  np.testing.assert_allclose(v_shift, v_grouped, rtol=1e-5)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5), g_shift, g_grouped)
