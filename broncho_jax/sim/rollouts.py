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
    out, oc = oracle_lib.expert_decision(path, oc, st.position, st.rotation, subgoal_s[j], ocfg, scene)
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


def _relabel_episode(scene, path, subgoal_s, num_subgoals, positions, rotations, fixed_goal, *, ocfg):
  carry = oracle_lib.initial_carry(path, positions[0])
  last = num_subgoals - 1

  def body(c, x):
    oc, j = c
    pos, rot, fixed = x
    goal = jnp.where(fixed >= 0, jnp.minimum(fixed, last), j)
    out, oc2 = oracle_lib.expert_decision(path, oc, pos, rot, subgoal_s[goal], ocfg, scene)
    # The tracked subgoal advances when the expert would switch at it. It is read only by tracked steps, whose
    # decision is toward it, so one decision serves both.
    j2 = jnp.where((out.action == A.Action.SWITCH) & (j < last), j + 1, j)
    rec = dict(action=out.action, acceptable=out.acceptable, goal=goal, generation=path.generation[oc2.progress])
    return (oc2, j2), rec

  return jax.lax.scan(body, (carry, jnp.int32(0)), (positions, rotations, fixed_goal))[1]


@functools.partial(jax.jit, static_argnames=("ocfg",))
def relabel_expert(path, subgoal_s, num_subgoals, positions, rotations, fixed_goal,
                   ocfg: oracle_lib.OracleConfig = oracle_lib.OracleConfig(), scene: Scene | None = None):
  """The expert's labels for states someone else flew, toward a plan's subgoals (goal relabelling).

  positions (T, 3), rotations (T, 3, 3): the visited states in order; `fixed_goal` (T,) int: the subgoal index
  each state is labelled toward, or -1 to track it (the first subgoal the expert would not yet have switched
  at, as if it had flown these states itself). Returns per-state records: action, acceptable (7,), goal index
  and the path generation at the state. Pad T to a fixed length to compile once. With the `scene` the labels
  also keep the tip off the wall (oracle.wall_guard).
  """
  return _relabel_episode(scene, path, subgoal_s, num_subgoals, positions, rotations, jnp.asarray(fixed_goal, jnp.int32),
                          ocfg=ocfg)
