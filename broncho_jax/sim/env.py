"""The simulated bronchoscopy environment: reset to a target, step discrete actions, observe frames.

`BronchoEnv` is the single-scope API the runtime's simulated robot and the data builders use;
`BatchedEnv` steps many scopes (one per plan) in one jitted call for data generation and evaluation.
The batched rollouts (expert, perturbed expert, random exploration) live in `rollouts.py`.
An observation carries the real-style frame, the current virtual subgoal, the pose, the generation of the
branch holding the tip, the contact flag and the subgoal index: the episode schema of docs/architecture.md.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax import actions as A
from broncho_jax.sim import appearance as appearance_lib
from broncho_jax.sim import kinematics, oracle as oracle_lib, planner, pose as pose_lib, render
from broncho_jax.sim.scene import containing_segment, scene_from_tree
from broncho_jax.sim.tree import AirwayTree


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  domain: str = "phantom"
  render: render.RenderConfig = render.RenderConfig()
  scope: kinematics.ScopeSpec = kinematics.ScopeSpec()
  oracle: oracle_lib.OracleConfig = oracle_lib.OracleConfig()
  plan: planner.PlanConfig = planner.PlanConfig()
  respiration_amplitude: float = 0.0   # fractional scale change (0.02-0.05 in vivo); 0 = still
  respiration_period_s: float = 4.0
  seconds_per_step: float = 3.0        # simulated clock per action (the dwell window)
  max_steps: int = 1500


class BronchoEnv:
  """One scope in one airway tree. Plans are cached per target."""

  def __init__(self, tree: AirwayTree, cfg: EnvConfig = EnvConfig(), appearance_seed: int = 0):
    self.tree, self.cfg = tree, cfg
    self.scene = scene_from_tree(tree)
    self.appearance = appearance_lib.appearance_for_domain(cfg.domain, appearance_seed)
    self.virtual_appearance = appearance_lib.virtual_appearance()
    self.carina = np.asarray(tree.root.end, np.float32)
    self._plans: dict[str, planner.Plan] = {}
    self._goal_cache: dict[str, np.ndarray] = {}
    self.plan: planner.Plan | None = None

  # --- planning ----------------------------------------------------------------------------------------
  def adopt_plans(self, plans: dict[str, planner.Plan]) -> None:
    """Takes plans made elsewhere for this tree and config (data_pipeline.generate.world's), so they are not
    made again: planning 17 targets costs ~8 s, as much as a short flight to all of them."""
    self._plans.update(plans)

  def plan_for(self, target: str, terminal_branch: int | None = None) -> planner.Plan:
    if target not in self._plans:
      if terminal_branch is None:
        from broncho_jax.sim import airway_gen  # local: the generator is only needed for named targets
        terminal_branch = airway_gen.plan_target_branches(self.tree, (target,))[target]
      self._plans[target] = planner.make_plan(self.tree, self.scene, target, terminal_branch, self.cfg.plan,
                                              self.cfg.scope, self.cfg.oracle)
    return self._plans[target]

  def subgoal_views(self, target: str) -> np.ndarray:
    """Virtual views of every subgoal of a target's plan, uint8 (J, H, W, 3), rendered once."""
    if target not in self._goal_cache:
      plan = self.plan_for(target)
      keys = jax.random.split(jax.random.key(0), plan.num_subgoals)
      images, _ = render.render_frames(self.scene, plan.subgoal_positions, plan.subgoal_rotations,
                                       self.virtual_appearance, keys, cfg=self.cfg.render, style="virtual")
      self._goal_cache[target] = np.asarray(render.to_uint8(images))
    return self._goal_cache[target]

  # --- episode -----------------------------------------------------------------------------------------
  def reset(self, target: str, seed: int = 0, start_offset_mm: float = 0.0, start_tilt_deg: float = 0.0,
            terminal_branch: int | None = None) -> dict[str, Any]:
    """Start an episode toward `target`; a seeded offset/tilt of the start pose gives diverse episodes."""
    self.plan = self.plan_for(target, terminal_branch)
    self.goals = self.subgoal_views(target)
    rng = np.random.default_rng(seed)
    offset = rng.uniform(-1, 1, 2) * start_offset_mm
    tilt = rng.uniform(-1, 1, 2) * start_tilt_deg
    pos, rot = planner.start_pose(self.plan.path, offset, tilt)
    self.state = kinematics.initial_state(pos, rot)
    self.oracle_carry = oracle_lib.initial_carry(self.plan.path, self.state.position)
    self.key = jax.random.fold_in(jax.random.key(seed), 7)
    self.t, self.subgoal, self.done, self.reached = 0, 0, False, False
    self.last_contact = False
    return self.observe()

  def step(self, action) -> tuple[dict[str, Any], dict[str, Any]]:
    if self.plan is None:
      raise RuntimeError("call reset() before step()")
    a = A.parse_action(action)
    if self.done:
      raise RuntimeError("episode is over; call reset()")
    self.state, info = _step_jit(self.scene, self.state, jnp.int32(a), self.cfg.scope)
    if a == A.Action.SWITCH:
      if self.subgoal == self.plan.num_subgoals - 1:
        self.done, self.reached = True, self._at_final_subgoal()
      else:
        self.subgoal += 1
    self.t += 1
    self.last_contact = bool(info.contact)
    if self.t >= self.cfg.max_steps:
      self.done = True
    return self.observe(), {"contact": bool(info.contact), "limited": bool(info.limited),
                            "moved_mm": float(info.moved_mm), "done": self.done, "reached": self.reached}

  def _at_final_subgoal(self) -> bool:
    d = np.linalg.norm(np.asarray(self.state.position) - self.plan.subgoal_positions[-1])
    return bool(d <= 2.0 * self.cfg.scope.translation_mm)

  def expert(self) -> oracle_lib.OracleOutput:
    """The oracle's decision for the current state and subgoal (advances its path-progress memory)."""
    out, self.oracle_carry = _expert_jit(self.plan.path, self.oracle_carry, self.state.position,
                                         self.state.rotation, jnp.float32(self.plan.subgoal_s[self.subgoal]),
                                         self.cfg.oracle, self.scene)
    return jax.device_get(out)

  def branch_id(self) -> int:
    return int(containing_segment(self.scene, self.state.position))

  def generation(self) -> int:
    return self.tree.branches[min(self.branch_id(), len(self.tree) - 1)].generation

  def route_generation(self) -> int | None:
    """The tip's generation if its branch is on the plan's route, else None (planner.route_generation)."""
    return planner.route_generation(self.tree, self.plan.route, min(self.branch_id(), len(self.tree) - 1))

  def breath_scale(self, step: int) -> float:
    """Airway scale at a step: 1 + A sin(2 pi t / T) with t the simulated clock."""
    phase = 2 * np.pi * step * self.cfg.seconds_per_step / self.cfg.respiration_period_s
    return float(1.0 + self.cfg.respiration_amplitude * np.sin(phase))

  def render_current(self, style: str = "real", repeat: int = 0) -> np.ndarray:
    """The scope's view at its current pose, uint8 (H, W, 3). `repeat` > 0 is another look at the same pose
    (a camera's next frame): the same view with fresh sensor noise."""
    params = self.appearance if style == "real" else self.virtual_appearance
    key = jax.random.fold_in(self.key, self.t)
    if repeat:
      key = jax.random.fold_in(key, 1_000_003 + int(repeat))
    key = key[None]
    img, _ = render.render_frames(self.scene, self.state.position[None], self.state.rotation[None], params, key,
                                  jnp.asarray([self.breath_scale(self.t)]), self.carina, cfg=self.cfg.render,
                                  style=style)
    return np.asarray(render.to_uint8(img))[0]

  def observe(self) -> dict[str, Any]:
    rot = np.asarray(self.state.rotation, np.float64)
    return {
        "image": self.render_current("real"),
        "goal": self.goals[self.subgoal],
        "position": np.asarray(self.state.position, np.float32),
        "quaternion": pose_lib.quat_from_matrix(rot).astype(np.float32),
        "generation": self.generation(),
        "contact": self.last_contact,
        "subgoal_index": self.subgoal,
        "num_subgoals": self.plan.num_subgoals,
        "step": self.t,
    }


_step_jit = jax.jit(kinematics.step_scope, static_argnums=3)
_expert_jit = jax.jit(oracle_lib.expert_decision, static_argnums=5)


def expert_plan(scene, plan: planner.Plan, state: kinematics.ScopeState, subgoal: int, cfg: EnvConfig = EnvConfig(),
                steps: int = 5, max_iters: int = 12) -> list[int]:
  """The expert's next `steps` motion actions from a scope state, rolled forward on the clean geometry (no
  rendering): what an ideal strategic planner would answer. Switches advance the subgoal and are not listed
  (the LLM plan schema has none); stops early at the final subgoal."""
  carry = oracle_lib.initial_carry(plan.path, state.position)
  out, j = [], int(subgoal)
  for _ in range(max_iters):
    if len(out) == steps:
      break
    dec, carry = _expert_jit(plan.path, carry, state.position, state.rotation, jnp.float32(plan.subgoal_s[j]),
                             cfg.oracle, scene)
    a = int(dec.action)
    if a == A.Action.SWITCH:
      if j >= plan.num_subgoals - 1:
        break
      j += 1
      continue
    out.append(a)
    state, _ = _step_jit(scene, state, jnp.int32(a), cfg.scope)
  return out


def stack_plans(plans: list[planner.Plan], offsets=None, tilts=None):
  """Stack plans for `rollout_expert`: paths, padded subgoal arc lengths, counts and start states."""
  j_max = max(p.num_subgoals for p in plans)
  paths = jax.tree.map(lambda *xs: jnp.stack(xs), *[p.path for p in plans])
  sub_s = np.stack([np.pad(p.subgoal_s, (0, j_max - p.num_subgoals), mode="edge") for p in plans])
  counts = np.asarray([p.num_subgoals for p in plans], np.int32)
  starts = []
  for i, p in enumerate(plans):
    off = (0.0, 0.0) if offsets is None else offsets[i]
    tilt = (0.0, 0.0) if tilts is None else tilts[i]
    starts.append(kinematics.initial_state(*planner.start_pose(p.path, off, tilt)))
  states = jax.tree.map(lambda *xs: jnp.stack(xs), *starts)
  return paths, jnp.asarray(sub_s), jnp.asarray(counts), states


@functools.partial(jax.jit, static_argnames=("spec", "cfg"))
def _batched_step(scene, states, subgoal, num_subgoals, done, actions, hold, params, keys, scales, center, *, spec,
                  cfg):
  """Kinematics + subgoal bookkeeping + real-style frames for B scopes in one call; `hold` rows do not move."""
  actions = jnp.where(done, A.Action.SWITCH, actions)
  moved, info = jax.vmap(kinematics.step_scope, in_axes=(None, 0, 0, None))(scene, states, actions, spec)
  states = jax.tree.map(lambda old, new: jnp.where(hold.reshape((-1,) + (1,) * (new.ndim - 1)), old, new),
                        states, moved)
  switched = (actions == A.Action.SWITCH) & ~done & ~hold
  last = subgoal >= num_subgoals - 1
  new_done = done | (switched & last)
  subgoal = jnp.where(switched & ~last, subgoal + 1, subgoal)
  images, _ = render.render_frames(scene, states.position, states.rotation, params, keys, scales, center, cfg=cfg,
                                   style="real")
  return states, subgoal, new_done, info, render.to_uint8(images)


class BatchedEnv:
  """B scopes, each toward its own target in one tree, stepped together in one jitted call."""

  def __init__(self, tree: AirwayTree, cfg: EnvConfig = EnvConfig(), appearance_seed: int = 0):
    self.single = BronchoEnv(tree, cfg, appearance_seed)  # shares plans, goal views and appearance
    self.cfg = cfg

  def reset(self, targets: list[str], seed: int = 0, start_offset_mm: float = 0.0,
            start_tilt_deg: float = 0.0) -> dict[str, np.ndarray]:
    plans = [self.single.plan_for(t) for t in targets]
    goals = [self.single.subgoal_views(t) for t in targets]
    j_max = max(len(g) for g in goals)
    self.goals = np.stack([np.concatenate([g, np.repeat(g[-1:], j_max - len(g), 0)]) for g in goals])
    rng = np.random.default_rng(seed)
    offsets = rng.uniform(-1, 1, (len(targets), 2)) * start_offset_mm
    tilts = rng.uniform(-1, 1, (len(targets), 2)) * start_tilt_deg
    self.plans = plans
    _, _, counts, self.states = stack_plans(plans, offsets, tilts)
    self.num_subgoals = counts
    b = len(targets)
    self.subgoal = jnp.zeros(b, jnp.int32)
    self.done = jnp.zeros(b, bool)
    self.t = 0
    self.key = jax.random.key(seed)
    return self._observe(self._render_now())

  def _render_now(self) -> np.ndarray:
    keys = jax.random.split(jax.random.fold_in(self.key, self.t), len(self.plans))
    scales = jnp.full(len(self.plans), self.single.breath_scale(self.t), jnp.float32)
    images, _ = render.render_frames(self.single.scene, self.states.position, self.states.rotation,
                                     self.single.appearance, keys, scales, self.single.carina,
                                     cfg=self.cfg.render, style="real")
    return np.asarray(render.to_uint8(images))

  def step(self, actions, hold=None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """One action per scope; rows where `hold` is True execute nothing (the paper's "no action", or a robot
    waiting for the LLM) and only capture a new frame."""
    actions = np.asarray(actions)
    hold = np.zeros(len(self.plans), bool) if hold is None else np.asarray(hold, bool)
    if actions.shape != (len(self.plans),) or actions.min() < 0 or actions.max() >= A.NUM_ACTIONS:
      raise ValueError(f"actions must be {len(self.plans)} ints in 0..{A.NUM_ACTIONS - 1}, got {actions!r}")
    self.t += 1
    keys = jax.random.split(jax.random.fold_in(self.key, self.t), len(self.plans))
    scales = jnp.full(len(self.plans), self.single.breath_scale(self.t), jnp.float32)
    self.states, self.subgoal, self.done, info, images = _batched_step(
        self.single.scene, self.states, self.subgoal, self.num_subgoals, self.done, jnp.asarray(actions, jnp.int32),
        jnp.asarray(hold), self.single.appearance, keys, scales, self.single.carina, spec=self.cfg.scope,
        cfg=self.cfg.render)
    return self._observe(np.asarray(images)), {"contact": np.asarray(info.contact), "done": np.asarray(self.done)}

  def _observe(self, images: np.ndarray) -> dict[str, np.ndarray]:
    sub = np.asarray(self.subgoal)
    return {"image": images, "goal": self.goals[np.arange(len(sub)), sub],
            "position": np.asarray(self.states.position), "subgoal_index": sub, "done": np.asarray(self.done)}
