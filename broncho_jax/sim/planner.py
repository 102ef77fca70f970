"""Preoperative planning: centerline path to a target, virtual subgoals, action priors and the arrow prompt.

As in the paper's pipeline (centerline from the trachea to the target, virtual views rendered along it),
with two choices of ours: subgoal poses are found by flying the expert oracle on the clean geometry along the
centerline, so every subgoal is reachable with the robot's own discrete actions; and subgoals are keyframes of
that flight, placed where the virtual view has changed enough from the previous subgoal's (SSIM below
`keyframe_ssim`). Evenly spaced subgoals were indistinguishable in the long, straight trachea (consecutive
views 8 mm apart had SSIM 1.00 there): a policy cannot learn when to switch between identical goal images,
and a trained agent that never switched stalled in the trachea. Keyframes put few subgoals where nothing
changes and dense ones around bifurcations, where the view changes within millimetres. The preop action prior of each subgoal transition is the relative pose of the two
virtual frames mapped to one of the six motion actions (the paper's rule), not the actions the flight used.
"""
from __future__ import annotations

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax import actions as A
from broncho_jax.sim import kinematics, oracle as oracle_lib, pose as pose_lib
from broncho_jax.sim.camera import Camera
from broncho_jax.sim.scene import Scene
from broncho_jax.sim.tree import AirwayTree

MAX_PATH_SAMPLES = 1024
KEYFRAME_BUCKET = 32   # keyframe selection renders its candidate views in batches of a multiple of this


@dataclasses.dataclass(frozen=True)
class PlanConfig:
  spacing_mm: float = 0.5          # centerline resampling
  start_mm: float = 15.0           # start this far down the trachea
  end_margin_mm: float = 1.0       # stop this short of the terminal branch's end
  subgoal_spacing_mm: float = 6.0  # minimum arc length between virtual subgoals
  keyframe_ssim: float = 0.7       # next subgoal where the view's SSIM to the last one drops below this (0: off,
                                   # evenly spaced by subgoal_spacing_mm)
  max_subgoal_spacing_mm: float = 0.0   # > 0: also a subgoal after this much arc length (0: never forced; a
                                        # forced subgoal that looks like the last one is a switch no one can see)
  max_flight_steps: int = 1200
  keyframe_after_bend: bool = True  # a pose the expert advances from right after a bend can be a subgoal (False:
                                    # only poses between two forward steps, generator version 2)


@dataclasses.dataclass
class Plan:
  """Everything preoperative for one target: path, subgoal poses, action priors."""
  target: str
  terminal_branch: int
  path: oracle_lib.PathArrays
  start_position: np.ndarray            # (3,)
  start_rotation: np.ndarray            # (3, 3)
  subgoal_positions: np.ndarray         # (J, 3)
  subgoal_rotations: np.ndarray         # (J, 3, 3)
  subgoal_s: np.ndarray                 # (J,) arc length of each subgoal
  subgoal_generation: np.ndarray        # (J,)
  preop_actions: np.ndarray             # (J,) int: prior action into subgoal j (from j-1; j=0 from start)

  @property
  def num_subgoals(self) -> int:
    return len(self.subgoal_s)

  @property
  def route(self) -> set[int]:
    """Branch ids the planned centreline passes through, trachea to terminal branch."""
    return set(np.unique(np.asarray(self.path.branch)[: int(self.path.count)]).tolist())


def route_generation(tree: AirwayTree, route: set[int], branch: int) -> int | None:
  """What one step of a flight adds to its *maximum generation*: the generation of the branch holding the tip
  when that branch is on the planned route (trachea = 0), None off it -- a tip that strays into a deeper branch
  beside the route has not reached that generation toward the target. The one definition of the eval harness
  (eval/closed_loop.py) and the runtime's summary (SimRobot.route_generation); a flight starts at 0."""
  return int(tree.branches[branch].generation) if branch in route else None


def path_arrays(tree: AirwayTree, terminal_branch: int, cfg: PlanConfig = PlanConfig()) -> oracle_lib.PathArrays:
  """The centerline from the trachea start to the terminal branch, padded to MAX_PATH_SAMPLES."""
  line = tree.centerline(tree.path_to(terminal_branch), cfg.spacing_mm)
  keep = (line["s"] >= cfg.start_mm) & (line["s"] <= line["s"][-1] - cfg.end_margin_mm)
  cols = {k: v[keep] for k, v in line.items()}
  cols["s"] = cols["s"] - cols["s"][0]
  n = len(cols["s"])
  if n > MAX_PATH_SAMPLES:
    raise ValueError(f"path to branch {terminal_branch} has {n} samples > {MAX_PATH_SAMPLES}; raise spacing_mm")
  pad = lambda a: np.concatenate([a, np.repeat(a[-1:], MAX_PATH_SAMPLES - n, axis=0)])  # noqa: E731
  return oracle_lib.PathArrays(
      points=jnp.asarray(pad(cols["points"]), jnp.float32), s=jnp.asarray(pad(cols["s"]), jnp.float32),
      radius=jnp.asarray(pad(cols["radius"]), jnp.float32), branch=jnp.asarray(pad(cols["branch"]), jnp.int32),
      generation=jnp.asarray(pad(cols["generation"]), jnp.int32), count=jnp.int32(n))


def start_pose(path: oracle_lib.PathArrays, offset_mm=(0.0, 0.0), yaw_pitch_deg=(0.0, 0.0)):
  """Pose at the path start looking down it, image-up = anterior, optionally offset and tilted."""
  p = np.asarray(path.points)
  direction = p[min(20, int(path.count) - 1)] - p[0]
  rot = pose_lib.look_rotation(direction, up_hint=(0.0, 1.0, 0.0))
  rot = rot @ pose_lib.rot_y(yaw_pitch_deg[0]) @ pose_lib.rot_x(yaw_pitch_deg[1])
  pos = p[0] + rot[:, 0] * offset_mm[0] + rot[:, 1] * offset_mm[1]
  return pos.astype(np.float32), rot.astype(np.float32)


def _flight_fn(scene: Scene, path, position, rotation, *, steps: int, spec, ocfg):
  """Fly the oracle toward the path's end on clean geometry: poses, arc lengths and actions per step."""
  state = kinematics.initial_state(position, rotation)
  carry = oracle_lib.initial_carry(path, state.position)
  end_s = path.s[path.count - 1]

  def body(c, _):
    st, oc, done = c
    out, oc = oracle_lib.expert_decision(path, oc, st.position, st.rotation, end_s, ocfg, scene)
    action = jnp.where(out.action == A.Action.SWITCH, A.Action.SWITCH, out.action)
    done = done | (action == A.Action.SWITCH)
    st2, _ = kinematics.step_scope(scene, st, jnp.where(done, A.Action.SWITCH, action), spec)
    # Record the pose the decision was made at, with its own arc length (not the post-step pose).
    rec = (st.position, st.rotation, path.s[oc.progress], path.generation[oc.progress], action, done)
    return (st2, oc, done), rec

  _, rec = jax.lax.scan(body, (state, carry, jnp.bool_(False)), None, length=steps)
  return rec


_fly = jax.jit(_flight_fn, static_argnames=("steps", "spec", "ocfg"))


def relative_pose_action(pos_a, rot_a, pos_b, rot_b, min_translation_mm: float = 0.5) -> int:
  """The one motion action that best explains the relative pose from virtual frame a to b (paper's rule)."""
  rel = rot_a.T @ rot_b
  fwd_b_in_a = rel[:, 2]
  yaw = np.rad2deg(np.arctan2(fwd_b_in_a[0], fwd_b_in_a[2]))
  pitch = np.rad2deg(np.arctan2(-fwd_b_in_a[1], fwd_b_in_a[2]))
  t = rot_a.T @ (np.asarray(pos_b) - np.asarray(pos_a))
  if max(abs(yaw), abs(pitch)) >= A.BEND_STEP_DEG / 2:
    if abs(yaw) >= abs(pitch):
      return int(A.Action.RIGHT if yaw > 0 else A.Action.LEFT)
    return int(A.Action.UP if pitch > 0 else A.Action.DOWN)
  if abs(t[2]) >= min_translation_mm:
    return int(A.Action.FORWARD if t[2] > 0 else A.Action.BACKWARD)
  return int(A.Action.FORWARD)


def _subgoal_indices(scene: Scene, positions, rotations, s, acts, pos0, rot0, cfg: PlanConfig) -> np.ndarray:
  """Flight steps that become subgoals, chosen among settled, aligned poses of the planning flight.

  Keyframes: walking the flight, a candidate becomes the next subgoal when it is at least
  `subgoal_spacing_mm` past the last one and its virtual view's SSIM to the last subgoal's (the start view for
  the first) is below `keyframe_ssim` (or `max_subgoal_spacing_mm` > 0 has passed). The final pose always ends
  the list.
  """
  n = len(s)
  # A candidate is a pose the flight's oracle advanced from: aligned with the path (heading error inside the
  # dead band), so the expert would switch there. Poses mid-turn at a bifurcation change the view most but are
  # not switch poses. The pose right after the turn into a branch is one, and it is the view that shows which
  # lumen the route takes: requiring a forward step before it as well (version 2) skipped it where the turn
  # ends close to the branch entrance, and the next subgoal was then inside the branch (measured: the
  # held-out phantom's left main bronchus, first seen 19 mm past the shared subgoal).
  prev_ok = (lambda a: a != A.Action.BACKWARD) if cfg.keyframe_after_bend else (lambda a: a == A.Action.FORWARD)
  cand = np.asarray([i for i in range(1, n - 1) if prev_ok(acts[i - 1]) and acts[i] == A.Action.FORWARD],
                    np.int64)
  idx, last_s = [], 0.0
  if cfg.keyframe_ssim > 0 and cand.size:
    from broncho_jax.sim import appearance, render  # local: planning-only rendering
    pos = np.concatenate([np.asarray(pos0)[None], positions[cand]]).astype(np.float32)
    rot = np.concatenate([np.asarray(rot0)[None], rotations[cand]]).astype(np.float32)
    # Padded (repeating the last pose) to a multiple of KEYFRAME_BUCKET views: every target has its own
    # candidate count, and each count compiled the renderer and the SSIM matrix afresh (~2 s per target,
    # most of a dataset build at test scale). The virtual style draws no noise, so the keys do not matter.
    m = len(pos)
    pad = -m % KEYFRAME_BUCKET
    pos, rot = np.concatenate([pos, np.repeat(pos[-1:], pad, 0)]), np.concatenate([rot, np.repeat(rot[-1:], pad, 0)])
    keys = jax.random.split(jax.random.key(0), len(pos))
    views, _ = render.render_frames(scene, jnp.asarray(pos), jnp.asarray(rot), appearance.virtual_appearance(),
                                    keys, style="virtual")
    # Only SSIMs to the last keyframe are read, so one column per keyframe (view 0 is the start view), not
    # the whole (C+1)^2 matrix: the pairs are the costly part (a Gaussian filter each), 3.6 s for 160 views.
    # Each view's own statistics are filtered once for all columns (a third of the filtering per column).
    moments = _view_moments(views)
    to_last = np.asarray(_ssim_to_view(moments, 0))
    for k, i in enumerate(cand, start=1):
      gap = s[i] - last_s
      if gap >= cfg.subgoal_spacing_mm and (to_last[k] < cfg.keyframe_ssim or 0 < cfg.max_subgoal_spacing_mm <= gap):
        idx.append(int(i))
        last_s = s[i]
        if k < m - 1:
          to_last = np.asarray(_ssim_to_view(moments, k))
  else:
    for i in cand:
      if s[i] - last_s >= cfg.subgoal_spacing_mm:
        idx.append(int(i))
        last_s = s[i]
  if not idx or idx[-1] != n - 1:
    idx.append(n - 1)
  return np.asarray(idx)


@jax.jit
def _view_moments(views: jax.Array):
  from broncho_jax.metrics.ssim import image_moments  # local: planning-only
  return image_moments(views)


@jax.jit
def _ssim_to_view(moments, j: jax.Array) -> jax.Array:
  """SSIM of every view against view `j`: column j of `ssim_matrix(views, views)`, the same pairs."""
  from broncho_jax.metrics.ssim import ssim_column  # local: planning-only
  return ssim_column(moments, j)


def make_plan(tree: AirwayTree, scene: Scene, target: str, terminal_branch: int, cfg: PlanConfig = PlanConfig(),
              spec: kinematics.ScopeSpec = kinematics.ScopeSpec(),
              ocfg: oracle_lib.OracleConfig = oracle_lib.OracleConfig()) -> Plan:
  path = path_arrays(tree, terminal_branch, cfg)
  pos0, rot0 = start_pose(path)
  positions, rotations, s, gen, acts, done = jax.device_get(
      _fly(scene, path, pos0, rot0, steps=cfg.max_flight_steps, spec=spec, ocfg=ocfg))
  n = int(np.argmax(done)) + 1 if done.any() else len(done)  # through the step that switched
  if not done.any():
    raise RuntimeError(f"planning flight to {target} did not reach the path end in {cfg.max_flight_steps} steps "
                       f"(stopped at s={s[-1]:.1f} of {float(path.s[int(path.count) - 1]):.1f} mm)")
  idx = _subgoal_indices(scene, positions[:n], rotations[:n], s[:n], acts[:n], pos0, rot0, cfg)
  sub_pos, sub_rot = positions[idx], rotations[idx]
  priors, prev_p, prev_r = [], pos0, rot0
  for p, r in zip(sub_pos, sub_rot):
    priors.append(relative_pose_action(prev_p, prev_r, p, r))
    prev_p, prev_r = p, r
  return Plan(target=target, terminal_branch=int(terminal_branch), path=path, start_position=pos0,
              start_rotation=rot0, subgoal_positions=sub_pos, subgoal_rotations=sub_rot,
              subgoal_s=s[idx].astype(np.float32), subgoal_generation=gen[idx].astype(np.int32),
              preop_actions=np.asarray(priors, np.int32))


def arrow_prompt(virtual_image: np.ndarray, plan: Plan, subgoal: int, camera: Camera,
                 ahead_mm: float = 12.0) -> np.ndarray:
  """The LLM's visual prompt: the virtual view with a red arrow towards the centerline's vanishing direction."""
  img = np.ascontiguousarray(virtual_image.copy())
  if img.dtype != np.uint8:
    img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
  pts, s = np.asarray(plan.path.points), np.asarray(plan.path.s)
  count = int(plan.path.count)
  j = min(int(np.searchsorted(s[:count], plan.subgoal_s[subgoal] + ahead_mm)), count - 1)
  cam_pt = plan.subgoal_rotations[subgoal].T @ (pts[j] - plan.subgoal_positions[subgoal])
  h, w = img.shape[:2]
  scale_x, scale_y = w / camera.width, h / camera.height
  centre = np.array([camera.cx * scale_x, camera.cy * scale_y])
  if cam_pt[2] > 1e-3:
    tip = camera.project(cam_pt) * np.array([scale_x, scale_y])
  else:  # behind the camera: point to the edge in its direction
    tip = centre + np.array([cam_pt[0], cam_pt[1]]) * 1e3
  vec = tip - centre
  norm = np.linalg.norm(vec)
  length = 0.35 * min(h, w)
  end = centre + (vec / norm * min(norm, length) if norm > 1e-6 else np.zeros(2))
  thickness = max(1, int(round(min(h, w) / 40)))
  cv2.arrowedLine(img, tuple(int(round(v)) for v in centre), tuple(int(round(v)) for v in end),
                  (255, 0, 0), thickness, tipLength=0.35)
  return img


def planning_flight(scene: Scene, plan: Plan, spec: kinematics.ScopeSpec = kinematics.ScopeSpec(),
                    ocfg: oracle_lib.OracleConfig = oracle_lib.OracleConfig(), max_steps: int = 1200):
  """The plan's own planning flight, every step of it: (positions (n, 3), rotations (n, 3, 3), actions (n,)),
  through the final switch. `make_plan` keeps only its keyframes as subgoals; a strategic agent that wants a
  prior at every planned step (eval/hierarchy.py, hierarchy "ours") reads the whole flight. Deterministic:
  the same start pose and geometry give the same flight, so its subgoal poses are among these poses."""
  positions, rotations, _, _, acts, done = jax.device_get(
      _fly(scene, plan.path, plan.start_position, plan.start_rotation, steps=max_steps, spec=spec, ocfg=ocfg))
  n = int(np.argmax(done)) + 1 if done.any() else len(done)
  return positions[:n], rotations[:n], np.asarray(acts[:n], np.int32)
