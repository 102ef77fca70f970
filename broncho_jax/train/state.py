"""Train state as a plain pytree, and the pure train / eval steps every model family shares.

A `Task` (one per model family) says how to build its NNX model and what its loss is; this module does the
rest. The model is split once (`nnx.split(model, nnx.Param, ...)`) into a static graphdef, the parameters
and the remaining state (batch statistics, dropout RNG streams); inside the jitted step the model is merged,
called, and split again, so the step is a pure function of pytrees: shardable, vmappable over replicas
(seeds / learning rates), checkpointable with orbax as-is.
"""
from __future__ import annotations

from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct


class Task(Protocol):
  """What a model family provides to the shared trainer."""

  name: str

  def build_model(self, config, rngs: nnx.Rngs) -> nnx.Module: ...

  def loss(self, model: nnx.Module, batch: dict, rng: jax.Array, train: bool) -> tuple[jax.Array, dict]: ...

  # Per-example arrays (leading axis = the batch): the trainer shards them like the batch and hands each
  # process its own rows back.
  def eval_outputs(self, model: nnx.Module, batch: dict) -> dict: ...


@struct.dataclass
class TrainState:
  step: jax.Array            # () int32
  params: Any                # nnx.State of nnx.Param
  model_state: Any           # nnx.State of everything else (batch stats, RNG streams)
  opt_state: Any
  rng: jax.Array             # raw key data (uint32), folded with the step for per-step randomness
  lr_scale: jax.Array        # () per-replica multiplier of the scheduled learning rate
  ema: Any = None            # EMA of params, or None


def init_model(task: Task, config, seed: int):
  model = task.build_model(config, nnx.Rngs(params=seed, dropout=seed + 1, default=seed + 2))
  return nnx.split(model, nnx.Param, ...)


def init_state(task: Task, config, tx: optax.GradientTransformation, seed: int, lr_scale: float = 1.0,
               ema: bool = False):
  """(graphdef, TrainState) of a freshly initialised model."""
  graphdef, params, rest = init_model(task, config, seed)
  state = TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state=rest, opt_state=tx.init(params),
                     rng=jax.random.key_data(jax.random.key(seed + 3)), lr_scale=jnp.float32(lr_scale),
                     ema=jax.tree.map(jnp.copy, params) if ema else None)
  return graphdef, state


def stack_states(states: list[TrainState]) -> TrainState:
  """Replicas as one state with a leading replica axis (for `jax.vmap`ed steps)."""
  return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


def unstack_state(state: TrainState, i: int) -> TrainState:
  return jax.tree.map(lambda x: x[i], state)


def make_train_step(task: Task, graphdef, tx: optax.GradientTransformation, ema_decay: float = 0.0
                    ) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
  """The pure train step (not jitted: callers jit it, possibly after vmapping over replicas)."""

  def step(state: TrainState, batch: dict):
    rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)

    def loss_fn(params, model_state):
      # NNX variables may only be updated in the trace that made them: rebuild the non-param state here so
      # batch statistics and RNG counters can advance inside the gradient trace.
      model = nnx.merge(graphdef, params, jax.tree.map(lambda x: x, model_state))
      loss, aux = task.loss(model, batch, rng, True)
      _, _, rest = nnx.split(model, nnx.Param, ...)
      return loss, (aux, rest)

    (loss, (aux, rest)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state.model_state)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    updates = jax.tree.map(lambda u: u * state.lr_scale, updates)
    params = optax.apply_updates(state.params, updates)
    ema = state.ema
    if ema is not None:
      ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, params)
    metrics = {"loss": loss, "grad_norm": optax.global_norm(grads), **aux}
    new = state.replace(step=state.step + 1, params=params, model_state=rest, opt_state=opt_state, ema=ema)
    return new, metrics

  return step


class LeafStep:
  """A train step jitted over the state's flat list of arrays, for loops that call it thousands of times.

  Why: a TrainState holds nnx.State trees whose leaves are nnx Variables, and every call of a step jitted
  over it flattens the state's Variables on the way in and builds new ones on the way out, in Python (the
  `cpu` reactive state: ~600 of them, ~5 ms of a ~55 ms step on this CPU, profiled). Jitted over the leaves
  (a plain list of arrays) the same step dispatches in C++; the TrainState is rebuilt only when the loop needs
  it (evals, checkpoints). Values are those of the step over the TrainState: the same function of the same
  arrays. The state is donated, as `loop.build` always did.
  """

  def __init__(self, step_fn: Callable, state: TrainState, **jit_kwargs):
    self.treedef = jax.tree.structure(state)

    def on_leaves(leaves, batch):
      new, metrics = step_fn(jax.tree.unflatten(self.treedef, leaves), batch)
      return jax.tree.leaves(new), metrics

    self.on_leaves = jax.jit(on_leaves, donate_argnums=0, **jit_kwargs)

  def leaves(self, state: TrainState) -> list:
    return jax.tree.leaves(state)

  def state(self, leaves: list) -> TrainState:
    return jax.tree.unflatten(self.treedef, leaves)

  def __call__(self, state: TrainState, batch: dict) -> tuple[TrainState, dict]:
    """One step on a TrainState (tests and one-off calls; the loops hold leaves and call `on_leaves`)."""
    leaves, metrics = self.on_leaves(self.leaves(state), batch)
    return self.state(leaves), metrics


def make_eval_step(task: Task, graphdef, use_ema: bool = False) -> Callable[[TrainState, dict], dict]:
  def step(state: TrainState, batch: dict):
    params = state.ema if (use_ema and state.ema is not None) else state.params
    model = nnx.merge(graphdef, params, state.model_state)
    return task.eval_outputs(model, batch)

  return step


def count_params(params) -> int:
  return int(sum(x.size for x in jax.tree.leaves(params)))
