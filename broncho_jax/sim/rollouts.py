"""Batched, jitted rollouts on geometry only (no rendering): where demonstrations and benchmarks come from.

- `rollout_expert`: the oracle flies each plan's subgoals; optionally perturbed: with probability
  `epsilon` per step a burst of random motion actions is executed instead, and the oracle recovers. Labels
  are always the expert's action at the visited state (DAgger-style), so perturbations widen the state
  distribution without corrupting labels: the paper notes expert demonstrations alone are too narrow.
- `rollout_explore`: random exploratory manoeuvres with wall contacts, as the paper's style-transfer
  paradigm; each step is a (pre pose, action, post pose) triplet.

Each rollout is one `lax.scan` over time, vmapped over scopes; frames are rendered afterwards in batches.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from broncho_jax import actions as A
from broncho_jax.sim import kinematics, oracle as oracle_lib
from broncho_jax.sim.scene import Scene, containing_segment


def _expert_episode(scene: Scene, path, subgoal_s, num_subgoals, state, key, miss_switch, *, steps, spec, ocfg,
                    epsilon, burst):
  carry = oracle_lib.initial_carry(path, state.position)

  def body(c, t):
    st, oc, j, done, left = c
    out, oc = oracle_lib.expert_decision(path, oc, st.position, st.rotation, subgoal_s[j], ocfg)
    k_start, k_act, k_miss = jax.random.split(jax.random.fold_in(key, t), 3)
    start = (left == 0) & (jax.random.uniform(k_start) < epsilon) & ~out.acceptable[A.Action.SWITCH]
    left = jnp.where(start, burst, left)
    random_motion = jax.random.randint(k_act, (), 0, len(A.MOTION_ACTIONS))
    # A missed switch: the robot goes on past a reached subgoal. The states after it (overshoot, goal now
    # behind) get the expert's label, switch, which a policy that only ever saw timely switches never learns.
    missed = (out.action == A.Action.SWITCH) & (jax.random.uniform(k_miss) < miss_switch)
    perturbed = (left > 0) | missed
    executed = jnp.where(left > 0, random_motion, jnp.where(missed, A.Action.FORWARD, out.action))
    executed = jnp.where(done, A.Action.SWITCH, executed).astype(jnp.int32)
    st2, info = kinematics.step_scope(scene, st, executed, spec)
    is_switch = executed == A.Action.SWITCH
    last = j == num_subgoals - 1
    rec = dict(position=st.position, rotation=st.rotation, action=out.action, executed=executed,
               acceptable=out.acceptable, subgoal=j, valid=~done, contact=info.contact & ~done,
               perturbed=perturbed & ~done, generation=path.generation[oc.progress],
               branch=containing_segment(scene, st.position), progress_s=path.s[oc.progress])
    j2 = jnp.where(is_switch & ~last & ~done, j + 1, j)
    done2 = done | (is_switch & last)
    return (st2, oc, j2, done2, jnp.maximum(left - 1, 0)), rec

  init = (state, carry, jnp.int32(0), jnp.bool_(False), jnp.int32(0))
  (final, _, _, done, _), rec = jax.lax.scan(body, init, jnp.arange(steps))
  return rec, final, done


@functools.partial(jax.jit, static_argnames=("steps", "spec", "ocfg", "burst"))
def rollout_expert(scene: Scene, paths, subgoal_s, num_subgoals, states, keys=None, epsilon=0.0, miss_switch=0.0,
                   *, steps: int, spec: kinematics.ScopeSpec = kinematics.ScopeSpec(),
                   ocfg: oracle_lib.OracleConfig = oracle_lib.OracleConfig(), burst: int = 2):
  """Batched expert episodes toward B plans (see `env.stack_plans`); `keys` (B,) and `epsilon` perturb them,
  `miss_switch` is the chance that a due subgoal switch is replaced by a forward step.

  Returns per-step records (each (B, steps, ...)), the final ScopeState and whether the final subgoal was
  switched. `valid` marks steps before the episode ended.
  """
  b = paths.count.shape[0]
  keys = jax.random.split(jax.random.key(0), b) if keys is None else keys
  fn = functools.partial(_expert_episode, steps=steps, spec=spec, ocfg=ocfg, epsilon=epsilon, burst=burst)
  return jax.vmap(fn, in_axes=(None, 0, 0, 0, 0, 0, None))(scene, paths, subgoal_s, num_subgoals, states, keys,
                                                          jnp.float32(miss_switch))


# Exploration: mostly bends and forward, some backward; this mix keeps the tip moving about and meeting walls.
_EXPLORE_LOGITS = jnp.log(jnp.asarray([0.30, 0.12, 0.145, 0.145, 0.145, 0.145]))


def _explore_episode(scene: Scene, state, key, *, steps, spec):
  def body(st, t):
    a = jax.random.categorical(jax.random.fold_in(key, t), _EXPLORE_LOGITS).astype(jnp.int32)
    st2, info = kinematics.step_scope(scene, st, a, spec)
    rec = dict(position=st.position, rotation=st.rotation, action=a, next_position=st2.position,
               next_rotation=st2.rotation, contact=info.contact, limited=info.limited,
               branch=containing_segment(scene, st.position))
    return st2, rec

  return jax.lax.scan(body, state, jnp.arange(steps))[1]


@functools.partial(jax.jit, static_argnames=("steps", "spec"))
def rollout_explore(scene: Scene, states, keys, *, steps: int, spec: kinematics.ScopeSpec = kinematics.ScopeSpec()):
  """Random exploration from B start states: per-step (pose, action, next pose, contact) records."""
  fn = functools.partial(_explore_episode, steps=steps, spec=spec)
  return jax.vmap(fn, in_axes=(None, 0, 0))(scene, states, keys)
