"""The streaming control step of the reactive agent: one jitted pure function per control cycle.

Every cycle brings one new frame. The embeddings of the previous P frames are kept in the stream state, so a
cycle encodes only the new frame; with late fusion the goal embedding is cached too and recomputed only when
the subgoal changes. One cycle therefore runs
  late fusion:  one backbone pass (obs encoder on the new frame), plus one more on a subgoal change;
  early fusion: two (obs encoder on the new frame, goal encoder on [new frame, goal]) -- the goal encoder
                sees the current frame, so nothing about the goal can be cached.
The step returns the logits and the top-K actions (best first) that the consensus with the strategic agent needs.

Parameters are prepared once with `stream_params(model)`: BatchNorm folded into the conv weights (inference uses
running statistics), dropout off, and the NNX module split into a static graph definition and a state pytree.
`stream_step` merges them inside jit, so it is a pure function over pytrees: vmappable, exportable with
jax.export, and equal to the full forward on the same frames (tests/models/test_models.py proves it).

At the first step of an episode (`started` False) the history is padded by repeating the first frame, which
is the convention the training data uses for the first steps of an episode.

`history_step` is the same control step for policies that need the raw frames (GNM stacks pixels): it keeps the
last P frames in its state and runs the whole forward each cycle.
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from broncho_jax.models.efficientnet import ConvBN, fold_batchnorm
from broncho_jax.models.layers import Dense, quantize_int8
from broncho_jax.models.reactive import ReactiveAgent
from broncho_jax.constants import FRAME_HW

MAX_TOP_K = 5
# The pointwise convs that go int8 in the bench's int8 step: in B0 those with >= 16384 weights are stage 4 on
# (80 -> 480 and wider), which at control-frame size (64x85) run on <= 24 pixels, so their cost is the kernel
# bytes read. The narrower early ones run on hundreds of pixels (compute, not bytes) and stay float32; making
# them int8 too bought no speed and tripled the logit error on the trained `small` agent (0.9% -> 2.9%).
INT8_POINTWISE_MIN = 16384
INT8_STEP = {"int8_dense": True, "int8_pointwise_min": INT8_POINTWISE_MIN}
# The weight formats a deployed step can take (`export --quantize`, `flight_report --quantize`), as
# `stream_params` options. Activations and accumulation stay float32 in all of them.
QUANTIZATIONS = {"float32": {}, "bf16": {"matmul_dtype": jnp.bfloat16}, "int8": INT8_STEP}


@struct.dataclass
class StreamParams:
  """A folded, eval-mode policy (ReactiveAgent, or GNM for `history_step`) as (graph definition, weights).

  A jitted call pays ~0.7 us per argument buffer, and the state has ~490 leaves, most of them small: biases,
  BatchNorm-folded shifts, LayerNorm parameters, int8 scales and the dropout RNG streams (~1.4 ms per batch-1 step
  when they were flattened as nnx Variables in Python, ~0.35 ms as a flat tuple). So the kernels (2-D and up)
  stay separate arrays in `leaves`, and every 0-D/1-D leaf is packed into one vector per dtype in `packed`
  (RNG keys as their raw key data); `layout` (static) says where each leaf goes back.
  """
  graphdef: nnx.GraphDef = struct.field(pytree_node=False)
  treedef: Any = struct.field(pytree_node=False)
  layout: tuple = struct.field(pytree_node=False)   # per leaf: ("leaf", i) | (dtype, offset, shape, key_impl)
  leaves: tuple[jax.Array, ...]
  packed: dict[str, jax.Array]

  @classmethod
  def from_state(cls, graphdef: nnx.GraphDef, state: nnx.State) -> "StreamParams":
    flat, treedef = jax.tree_util.tree_flatten(state)
    leaves, layout, pieces, sizes = [], [], {}, {}
    for x in flat:
      x = jnp.asarray(x)
      if x.ndim >= 2:
        layout.append(("leaf", len(leaves)))
        leaves.append(x)
        continue
      impl = None
      if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        impl, x = str(jax.random.key_impl(x)), jax.random.key_data(x)
      offset = sizes.get(x.dtype.name, 0)
      layout.append((x.dtype.name, offset, tuple(x.shape), impl))
      pieces.setdefault(x.dtype.name, []).append(x.reshape(-1))
      sizes[x.dtype.name] = offset + int(x.size)
    packed = {k: jnp.concatenate(v) for k, v in pieces.items()}
    return cls(graphdef, treedef, tuple(layout), tuple(leaves), packed)

  @property
  def state(self) -> nnx.State:
    flat = []
    for entry in self.layout:
      if entry[0] == "leaf":
        flat.append(self.leaves[entry[1]])
        continue
      dtype, offset, shape, impl = entry
      size = int(np.prod(shape, dtype=np.int64))
      x = self.packed[dtype][offset:offset + size].reshape(shape)
      flat.append(x if impl is None else jax.random.wrap_key_data(x, impl=impl))
    return jax.tree_util.tree_unflatten(self.treedef, flat)

  @property
  def model(self) -> ReactiveAgent:
    return nnx.merge(self.graphdef, self.state)


class StreamState(NamedTuple):
  obs_emb: jax.Array    # (B, P, d): embeddings of the P previous frames, oldest first
  goal_emb: jax.Array   # (B, d): the cached goal embedding (late fusion; unused for early fusion)
  started: jax.Array    # (B,) bool: a frame has been seen in this episode
  has_goal: jax.Array   # (B,) bool: goal_emb holds the current subgoal's embedding


def stream_params(model: nnx.Module, fold: bool = True, matmul_dtype: Any = jnp.float32,
                  transpose_kernels: bool = True, int8_dense: bool = False,
                  int8_pointwise_min: int | None = None) -> StreamParams:
  """Inference parameters for the streaming step (the model itself is left untouched).

  `transpose_kernels` stores every dot's kernel (out, in) (see `layers.matmul`): a batch-1 step has 3 rows
  in the transformer and a few pixels in the backbone's last stages, where that layout streams faster.

  `matmul_dtype=jnp.bfloat16` stores the kernels of every dot (1x1 convs, projections, transformer, MLP) in
  bfloat16; activations stay float32 and the dots accumulate in float32. A batch-1 step is bound by the bytes
  of weights it streams from memory (~70 MB in float32 for late fusion), so this halves most of that traffic;
  logits then differ by ~1e-2 relative from the float32 step.

  `int8_dense` stores the Dense layers' kernels (transformer, projections, MLP head; nothing in the backbones)
  in int8 with per-output-channel scales and quantises their inputs per row at run time (`layers.matmul`):
  a quarter of the float32 bytes; `broncho bench policy` reports the step and its agreement with float32.
  `int8_pointwise_min` does the same for the backbones' pointwise convs with at least that many weights
  (`INT8_POINTWISE_MIN` is the bench's choice); depthwise convs, the stem and squeeze-excite stay float32.
  """
  prepared = fold_batchnorm(model) if fold else nnx.clone(model)
  prepared.eval()
  if hasattr(prepared, "aux_head"):   # training-only heads (ReactiveAgent.with_aux): no step reads them, so
    del prepared.aux_head             # a bundle carries the same weights with or without them
  for path, module in _dot_modules(prepared):
    w = module.kernel[...].astype(matmul_dtype)
    if transpose_kernels and not module.kernel_transposed:
      w, module.kernel_transposed = w.T, True
    wide_pointwise = (int8_pointwise_min is not None and isinstance(module, ConvBN)
                      and w.size >= int8_pointwise_min)
    head_dense = isinstance(module, Dense) and not any(str(p).endswith("encoder") for p in path)
    if wide_pointwise or (int8_dense and head_dense):
      w, scale = quantize_int8(w, module.kernel_transposed)
      module.kernel_scale = nnx.Param(scale)
    module.kernel = nnx.Param(w)
  return StreamParams.from_state(*nnx.split(prepared))


def check_quantization(quantize: str) -> None:
  if quantize not in QUANTIZATIONS:
    raise ValueError(f"unknown quantization {quantize!r} (known: {', '.join(QUANTIZATIONS)})")


def quantized_params(model: nnx.Module, quantize: str = "float32") -> StreamParams:
  """`stream_params` in one of the named weight formats of `QUANTIZATIONS`."""
  check_quantization(quantize)
  return stream_params(model, **QUANTIZATIONS[quantize])


def quantization_agreement(model: nnx.Module, quantize: str, obs: jax.Array, goal: jax.Array) -> dict[str, float]:
  """How far the `quantize` step's logits are from the float32 step's on the same (obs, goal) batch:
  top-1 agreement, top-3 set agreement and the largest logit difference relative to the largest logit."""
  ref = np.asarray(full_forward_logits(stream_params(model), obs, goal))
  got = np.asarray(full_forward_logits(quantized_params(model, quantize), obs, goal))
  top3 = lambda x: np.sort(np.argsort(-x, axis=-1)[:, :3], axis=-1)
  return {"top1_agreement": float(np.mean(ref.argmax(-1) == got.argmax(-1))),
          "top3_set_agreement": float(np.mean(np.all(top3(ref) == top3(got), axis=-1))),
          "logit_max_rel_err": float(np.abs(got - ref).max() / max(np.abs(ref).max(), 1e-12))}


def _dot_modules(model: nnx.Module) -> list[tuple[tuple, nnx.Module]]:
  """(path, module) of the modules whose kernels feed dots: Dense layers and pointwise convs (depthwise and the
  stem do not). Dense layers inside a backbone (squeeze-excite) sit under an `*encoder` path."""
  return [(path, m) for path, m in nnx.iter_modules(model)
          if isinstance(m, Dense) or (isinstance(m, ConvBN) and m.kind == "pointwise")]


def init_stream_state(params: StreamParams, batch_size: int = 1) -> StreamState:
  """The state at the start of an episode: nothing seen, no goal embedded."""
  cfg = params.model.cfg
  d, p = cfg.d_model, cfg.context_size
  return StreamState(obs_emb=jnp.zeros((batch_size, p, d), jnp.float32),
                     goal_emb=jnp.zeros((batch_size, d), jnp.float32),
                     started=jnp.zeros((batch_size,), bool),
                     has_goal=jnp.zeros((batch_size,), bool))


def reset_episodes(state: StreamState, done: jax.Array) -> StreamState:
  """Forgets history and goal for the batch rows where `done` is True (batched closed-loop evaluation)."""
  keep = ~jnp.asarray(done, bool)
  return state._replace(started=state.started & keep, has_goal=state.has_goal & keep)


def _stream_step(params: StreamParams, state: StreamState, frame: jax.Array, goal: jax.Array,
                 goal_changed: jax.Array, k: int) -> tuple[jax.Array, jax.Array, StreamState]:
  model = params.model
  b = frame.shape[0]
  emb = model.encode_obs(frame)                                   # (B, d): the only obs-encoder pass
  history = jnp.where(state.started[:, None, None], state.obs_emb, emb[:, None])
  obs_emb = jnp.concatenate([history, emb[:, None]], axis=1)     # (B, P+1, d), oldest first
  if model.cfg.fusion == "late":
    need = jnp.broadcast_to(jnp.asarray(goal_changed, bool), (b,)) | ~state.has_goal
    # lax.cond runs the goal encoder only on cycles where some row's subgoal changed.
    goal_emb = jax.lax.cond(
        jnp.any(need),
        lambda: jnp.where(need[:, None], model.encode_goal(goal), state.goal_emb),
        lambda: state.goal_emb)
  else:
    goal_emb = model.encode_goal(goal, frame)
  logits = model.decide(obs_emb, goal_emb)
  _, topk = jax.lax.top_k(logits, k)
  new_state = StreamState(obs_emb=obs_emb[:, 1:], goal_emb=goal_emb,
                          started=jnp.ones((b,), bool), has_goal=jnp.ones((b,), bool))
  return logits, topk, new_state


@functools.partial(jax.jit, static_argnames=("k",))
def stream_step(params: StreamParams, state: StreamState, frame: jax.Array, goal: jax.Array,
                goal_changed: jax.Array | bool, k: int = MAX_TOP_K) -> tuple[jax.Array, jax.Array, StreamState]:
  """One control cycle: frame (B, H, W, 3), goal (B, H, W, 3), goal_changed (B,) or scalar bool.

  Returns logits (B, A), the top-k action indices (B, k) in decreasing logit order, and the new state.
  """
  if not 1 <= k <= MAX_TOP_K:
    raise ValueError(f"top-k must be in 1..{MAX_TOP_K}, got {k}")
  return _stream_step(params, state, frame, goal, goal_changed, k)


class HistoryState(NamedTuple):
  frames: jax.Array     # (B, P, H, W, 3): the P previous frames, oldest first
  started: jax.Array    # (B,) bool


def init_history_state(params: StreamParams, batch_size: int = 1, hw: tuple[int, int] = FRAME_HW) -> HistoryState:
  p = params.model.cfg.context_size
  return HistoryState(jnp.zeros((batch_size, p) + tuple(hw) + (3,), jnp.float32), jnp.zeros((batch_size,), bool))


@functools.partial(jax.jit, static_argnames=("k",))
def history_step(params: StreamParams, state: HistoryState, frame: jax.Array, goal: jax.Array,
                 k: int = MAX_TOP_K) -> tuple[jax.Array, jax.Array, HistoryState]:
  """The control step of a policy that needs raw frames (GNM stacks pixels, so no embedding can be cached):
  keeps the last P frames and runs the full forward. Same outputs as `stream_step`; works for any model with
  the `(obs_BxTxHxWx3, goal) -> logits` signature, the reactive agent included (at full cost)."""
  frame = frame.astype(jnp.float32) / 255.0 if frame.dtype == jnp.uint8 else frame
  history = jnp.where(state.started[:, None, None, None, None], state.frames, frame[:, None])
  obs = jnp.concatenate([history, frame[:, None]], axis=1)
  logits = params.model(obs, goal)
  _, topk = jax.lax.top_k(logits, k)
  return logits, topk, HistoryState(obs[:, 1:], jnp.ones_like(state.started))


def full_forward_logits(params: StreamParams, obs: jax.Array, goal: jax.Array) -> jax.Array:
  """The non-streaming forward on the same folded parameters (obs (B, P+1, H, W, 3)), for tests and checks."""
  return _full_forward(params, obs, goal)


@jax.jit
def _full_forward(params: StreamParams, obs: jax.Array, goal: jax.Array) -> jax.Array:
  return params.model(obs, goal)
