"""Controllable reactive agents: the expert's decision, made wrong on purpose at a set rate and in a set way.

A trained reactive agent fails in ways nobody chose, so it cannot say which failure the hierarchy rescues.
`ControllableReactive` is the expert oracle the harness already flies (eval/policies.py `_OraclePolicy`),
wrapped to behave like a fallible network: it emits 7 logits through the `logits_fn(obs, goal)` interface
`HierarchicalController` takes, so the consensus's top-K applies unchanged. Error kinds (per eligible cycle,
with probability `rate`; the expert's own label then sits at rank `rank`, 1-based, default 2):

  random            top-1 is an action outside the expert's acceptable set (switch included: a network's
                    premature switch is one of its random errors);
  mirrored          near a split on the route (the tip within `near_split_mm` of a path sample where the
                    route's branch changes) a left/right label is swapped: the turn into the wrong child;
  premature_switch  a cycle whose label is a motion: top-1 is switch;
  late_switch       a cycle whose label is switch: top-1 is the expert's motion toward the *next* subgoal (the
                    agent flies on as if it had switched, its subgoal index left behind);
  stuck_forward     a cycle whose label is not forward: top-1 is forward.

The rest of the ranking is a modelling choice stated here because it matters to the consensus: after the
expert's label come its other acceptable actions (a trained network ranks plausible actions high), then the
remaining actions in a seeded random order. On a clean cycle the label is top-1 and the same rule fills the
rest. Draws come from one numpy generator per scope seeded by (seed, crc32 of the kind, row): two runs with the
same seed emit the same logits.

`ExpertProbe` is the shared per-cycle expert decision: the oracle the harness flies (sim/oracle.py, as
eval/policies.py `_OraclePolicy` calls it), for every scope in one vmapped call, cached by step, so the
controller's decision log and the agent read one oracle call and each scope's path-progress memory advances
once per cycle.
"""
from __future__ import annotations

import functools
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax import actions as A
from broncho_jax.sim import oracle as oracle_lib

ERROR_KINDS = ("none", "random", "mirrored", "premature_switch", "late_switch", "stuck_forward")


@functools.partial(jax.jit, static_argnums=(5,))
def _expert_all(paths, carries, positions, rotations, subgoal_s, ocfg, scene):
  """The expert's decision for every scope in one call (one dispatch per cycle instead of one per scope)."""
  return jax.vmap(oracle_lib.expert_decision, in_axes=(0, 0, 0, 0, 0, None, None))(
      paths, carries, positions, rotations, subgoal_s, ocfg, scene)


class ExpertProbe:
  """The expert's decision (label, acceptable set) for every scope at the current step, computed once, for all
  scopes together (the oracle's path-progress memory of each scope advances once per cycle)."""

  def bind(self, env) -> None:
    self.env = env
    plans = env.plans
    self.paths = jax.tree.map(lambda *xs: jnp.stack(xs), *[p.path for p in plans])
    self.carries = jax.vmap(oracle_lib.initial_carry)(self.paths, jnp.asarray(env.states.position))
    self.progress = np.asarray(self.carries.progress)
    self._subgoal_s = [np.asarray(p.subgoal_s, np.float32) for p in plans]
    self._step, self._labels, self._acceptable = -1, None, None
    # Arc lengths where the planned route passes from one branch into the next: the bifurcations.
    self.splits = []
    for p in plans:
      branch, s, n = np.asarray(p.path.branch), np.asarray(p.path.s), int(p.path.count)
      self.splits.append(s[1:n][branch[1:n] != branch[: n - 1]])

  def _decide_all(self) -> None:
    sub = np.asarray(self.env.subgoal)
    sub_s = jnp.asarray([s[min(int(j), len(s) - 1)] for s, j in zip(self._subgoal_s, sub)], jnp.float32)
    dec, self.carries = _expert_all(self.paths, self.carries, self.env.states.position, self.env.states.rotation,
                                    sub_s, self.env.cfg.oracle, self.env.single.scene)
    self._labels, self._acceptable = np.asarray(dec.action), np.asarray(dec.acceptable, bool)
    self.progress = np.asarray(self.carries.progress)
    self._step = self.env.t

  def decision(self, i: int) -> tuple[int, np.ndarray]:
    """(label, acceptable (7,) bool) of scope i toward its active subgoal at this step."""
    if self.env.t != self._step:
      self._decide_all()
    return int(self._labels[i]), self._acceptable[i]

  def toward(self, i: int, subgoal: int) -> int:
    """The expert's label toward another subgoal of scope i's plan from its pose now (memory not advanced)."""
    from broncho_jax.sim import env as env_lib
    plan = self.env.plans[i]
    j = min(int(subgoal), plan.num_subgoals - 1)
    carry = jax.tree.map(lambda x: x[i], self.carries)
    dec, _ = env_lib._expert_jit(plan.path, carry, self.env.states.position[i], self.env.states.rotation[i],
                                 jnp.float32(plan.subgoal_s[j]), self.env.cfg.oracle, self.env.single.scene)
    return int(dec.action)

  def near_split(self, i: int, within_mm: float) -> bool:
    s_tip = float(np.asarray(self.env.plans[i].path.s)[int(self.progress[i])])
    return bool(self.splits[i].size) and float(np.min(np.abs(self.splits[i] - s_tip))) <= within_mm


def ranked_logits(order: list[int]) -> np.ndarray:
  """Logits whose descending order is `order` (7 distinct actions): rank 0 gets 7, rank 6 gets 1."""
  logits = np.zeros(A.NUM_ACTIONS, np.float32)
  for r, a in enumerate(order):
    logits[a] = float(A.NUM_ACTIONS - r)
  return logits


def ranking(top1: int, label: int, acceptable: np.ndarray, rank: int, rng: np.random.Generator) -> list[int]:
  """Top-1 first, the expert's label at `rank` (1-based; rank 1 means top1 is the label), its other acceptable
  actions next, the remaining actions shuffled."""
  others = [a for a in np.flatnonzero(acceptable) if a not in (top1, label)]
  rest = [a for a in range(A.NUM_ACTIONS) if a not in (top1, label) and a not in others]
  rest = [rest[k] for k in rng.permutation(len(rest))]
  tail = [int(a) for a in others] + [int(a) for a in rest]
  if top1 == label:
    return [label] + tail
  pos = max(int(rank) - 1, 1)
  return ([top1] + tail[: pos - 1] + [label] + tail[pos - 1:])[: A.NUM_ACTIONS]


class ControllableReactive:
  """A logits_fn `(obs, goal) -> (B, 7)` from the expert with injected errors (module docstring).
  `bind(env)` starts its episode; `errors[i]` counts the cycles made wrong for scope i."""

  def __init__(self, kind: str = "random", rate: float = 0.0, *, rank: int = 2, seed: int = 0,
               near_split_mm: float = 6.0):
    if kind not in ERROR_KINDS:
      raise ValueError(f"unknown error kind {kind!r}; use one of {ERROR_KINDS}")
    if not 0.0 <= rate <= 1.0 or not 2 <= rank <= A.NUM_ACTIONS:
      raise ValueError(f"rate must be in [0, 1] and rank in 2..{A.NUM_ACTIONS}, got {rate}, {rank}")
    self.kind, self.rate, self.rank, self.seed = kind, float(rate), int(rank), int(seed)
    self.near_split_mm = float(near_split_mm)
    self.probe = ExpertProbe()

  def bind(self, env) -> None:
    self.env = env
    self.probe.bind(env)
    tag = zlib.crc32(self.kind.encode())
    self.rngs = [np.random.default_rng([self.seed, tag, i]) for i in range(len(env.plans))]
    self.errors = np.zeros(len(env.plans), int)

  def _wrong_top1(self, i: int, label: int, acceptable: np.ndarray, rng) -> int | None:
    """The erroneous top-1 for this cycle, or None when the kind does not apply here."""
    k = self.kind
    if k == "random":
      wrong = [a for a in range(A.NUM_ACTIONS) if not acceptable[a]]
      return int(wrong[int(rng.integers(len(wrong)))]) if wrong else None
    if k == "mirrored":
      mirror = {int(A.Action.LEFT): int(A.Action.RIGHT), int(A.Action.RIGHT): int(A.Action.LEFT)}
      return mirror.get(label) if label in mirror and self.probe.near_split(i, self.near_split_mm) else None
    if k == "premature_switch":
      return int(A.Action.SWITCH) if label != A.Action.SWITCH else None
    if k == "late_switch":
      if label != A.Action.SWITCH:
        return None
      nxt = self.probe.toward(i, int(np.asarray(self.env.subgoal)[i]) + 1)
      return nxt if nxt != A.Action.SWITCH else int(A.Action.FORWARD)
    if k == "stuck_forward":
      return int(A.Action.FORWARD) if label != A.Action.FORWARD else None
    return None

  def __call__(self, obs, goal) -> np.ndarray:
    del goal
    out = np.zeros((len(obs), A.NUM_ACTIONS), np.float32)
    done = np.asarray(self.env.done)
    for i in range(len(obs)):
      if done[i]:
        out[i] = ranked_logits([int(A.Action.SWITCH)] + [a for a in range(6)])
        continue
      label, acceptable = self.probe.decision(i)
      rng = self.rngs[i]
      top1 = label
      # The draw happens on every cycle, eligible or not, so changing the kind's eligibility elsewhere in the
      # flight does not shift the random stream of later cycles.
      if rng.random() < self.rate:
        wrong = self._wrong_top1(i, label, acceptable, rng)
        if wrong is not None and wrong != label:
          top1 = wrong
          self.errors[i] += int(not acceptable[wrong])   # a "stuck" forward may happen to be acceptable
      out[i] = ranked_logits(ranking(top1, label, acceptable, self.rank, rng))
    return out
