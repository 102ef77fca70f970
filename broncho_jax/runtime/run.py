"""`broncho run`: assemble bundle, robot, camera, goals, safety and recorder, fly, and report.

`run_bundle` is what the CLI calls. Robots: "sim" (the simulated scope in the default phantom) or "serial"
(pyserial, docs/serial_protocol.md). Cameras: "sim" (only with the sim robot: it looks through the simulated
scope), "device" (OpenCV capture index), "video" (a file). Route: the virtual subgoal views of the target's
plan with their arrow prompts, generations and preop priors -- from the phantom's planner, unless `goals_dir`
gives the subgoal views as images (a user's CT-derived plan; sorted file names give the order).
`strategic`: None (the reactive agent alone), "preop" (the strategic agent with the route's preop priors),
or any object with `step(ctx) -> Decision` (e.g. an `agents.StrategicAgent` with LLM guidance and a critic).
Every run is recorded under `record_dir` (docs/recorded_format.md); the summary's `episode_dir` names it.
An error inside the loop stops the robot and ends the run as aborted (summary `aborted`, `stop_reason`
"error: ..."): `broncho run` then exits with status 1.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys

import cv2
import numpy as np

from broncho_jax.runtime import cameras as cam_lib
from broncho_jax.runtime.bundle import load_bundle
from broncho_jax.runtime.frames import FrameCheckConfig, FrameChecker
from broncho_jax.runtime.loop import ControlLoop, FakeClock, RealClock
from broncho_jax.runtime.recorder import Recorder
from broncho_jax.runtime.safety import EStop, SafetyLayer, SafetyLimits, SignalEStop
from broncho_jax.constants import FRAME_HW

DEFAULT_RECORD_DIR = os.path.join("runs", "recorded")


def load_goals(goals_dir: str, hw: tuple[int, int]) -> np.ndarray:
  """Subgoal images of a directory (PNG/JPEG, sorted by name) as uint8 (J, H, W, 3) RGB at the model size."""
  names = sorted(n for n in os.listdir(goals_dir) if n.lower().endswith((".png", ".jpg", ".jpeg")))
  if not names:
    raise ValueError(f"{goals_dir}: no goal images (.png/.jpg)")
  goals = []
  for n in names:
    img = cv2.imread(os.path.join(goals_dir, n), cv2.IMREAD_COLOR)
    if img is None:
      raise ValueError(f"{goals_dir}/{n}: not a readable image")
    goals.append(cam_lib.crop_resize(img[..., ::-1], hw))
  return np.stack(goals)


def plan_route(env, target: str) -> dict:
  """The preoperative route of a simulated airway: subgoal views, the LLM's arrow prompts, generations, priors."""
  from broncho_jax.sim import planner
  plan, goals = env.plan_for(target), env.subgoal_views(target)
  camera = env.cfg.render.camera
  return {"goals": goals, "target": target,
          "arrow_views": np.stack([planner.arrow_prompt(goals[j], plan, j, camera) for j in range(len(goals))]),
          "subgoal_generations": [int(g) for g in plan.subgoal_generation],
          "terminal_generation": int(env.tree.branches[plan.terminal_branch].generation),
          "preop_actions": np.asarray(plan.preop_actions)}


def phantom_route(target: str) -> dict:
  """The default phantom's route toward `target` (the phantom experiments' plan, for a real robot)."""
  from broncho_jax.sim import airway_gen, env as env_lib
  return plan_route(env_lib.BronchoEnv(airway_gen.default_phantom()), target)


def make_strategic(strategic, route: dict, world=None, critic=None, llm_error_rate: float = 0.2):
  """None, an object with `step(ctx)`, "preop" (the strategic agent with the route's preop priors alone), or
  "full": preop + LLM guidance through the oracle-backed simulated provider (sim robot only; its latency is
  simulated, not slept) + the consensus with the bundle's world-model critic when it has one."""
  if strategic is None or hasattr(strategic, "step"):
    return strategic
  if strategic == "full":
    from broncho_jax.agents import Consensus, LLMGuidance, PreopGuidance, SimulatedProvider, StrategicAgent
    if world is None or route.get("preop_actions") is None:
      raise ValueError("--strategic full simulates the LLM with the simulator's expert: it needs --robot sim")
    from broncho_jax.sim.env import expert_plan
    env = world.env
    oracle = lambda: expert_plan(env.scene, env.plan, env.state, env.subgoal, env.cfg)  # noqa: E731
    provider = SimulatedProvider(oracle, error_rate=llm_error_rate, latency_s=42.3, latency_jitter_s=7.8,
                                 simulated_time=True)
    return StrategicAgent(preop=PreopGuidance(route["preop_actions"]), llm=LLMGuidance(provider, backoff_s=0.0),
                          consensus=Consensus(critic=critic))
  if strategic == "preop":
    from broncho_jax.agents import PreopGuidance, StrategicAgent
    if route.get("preop_actions") is None:
      raise ValueError("--strategic preop needs a planned route (sim robot or phantom plan), not --goals-dir")
    return StrategicAgent(preop=PreopGuidance(route["preop_actions"]))
  raise ValueError(f"unknown strategic agent {strategic!r}; use preop or pass an object with step(ctx)")


def make_hardware(robot: str, camera: str, target: str, *, port: str | None = None, baudrate: int = 115200,
                  device: int | str = 0, video: str | None = None, seed: int = 0, hw=FRAME_HW):
  """(robot, camera, world or None) for the names the CLI takes."""
  if robot not in ("sim", "serial"):
    raise ValueError(f"unknown robot {robot!r}; use sim or serial")
  if camera not in ("sim", "device", "video"):
    raise ValueError(f"unknown camera {camera!r}; use sim, device or video")
  if camera == "sim" and robot != "sim":
    raise ValueError("--camera sim looks through the simulated scope: it needs --robot sim")
  world = None
  if robot == "sim":
    from broncho_jax.runtime.robots import SimRobot, SimWorld
    world = SimWorld(target, seed=seed)
    bot = SimRobot(world)
  else:
    if not port:
      raise ValueError("--robot serial needs --port (e.g. /dev/ttyACM0)")
    from broncho_jax.runtime.serial_robot import SerialRobot
    bot = SerialRobot(port, baudrate)
  if camera == "sim":
    cam = cam_lib.SimCamera(world)
  elif camera == "device":
    cam = cam_lib.DeviceCamera(device, hw)
  else:
    if not video:
      raise ValueError("--camera video needs --video FILE")
    cam = cam_lib.VideoCamera(video, hw)
  return bot, cam, world


def run_bundle(bundle_dir: str, robot: str = "sim", camera: str = "sim", target: str = "RB1", dwell: float = 3.0,
               json_out: bool = False, max_steps: int = 600, *, record_dir: str = DEFAULT_RECORD_DIR,
               port: str | None = None, baudrate: int = 115200, device: int | str = 0, video: str | None = None,
               goals_dir: str | None = None, strategic=None, seed: int = 0, status: bool = True,
               allow_jax_mismatch: bool = False, domain: str | None = None, key_estop: bool | None = None,
               stream=None) -> dict:
  """Loads and verifies the bundle, flies toward `target`, records the episode; returns the summary.

  With `json_out` the last line written to `stream` (stdout) is the summary as one JSON object; otherwise a
  short human-readable report. `dwell` 0 with the sim robot runs in simulated time (no sleeping at all).
  E-stop: Ctrl-C / SIGTERM always; x or Esc on the terminal when `key_estop` (default: stdin is a terminal).
  """
  stream = stream or sys.stdout
  bundle = load_bundle(bundle_dir, allow_jax_mismatch=allow_jax_mismatch)
  for w in bundle.warnings:
    print(f"bundle: {w}", file=sys.stderr)
  hw = tuple(bundle.image_shape[:2])
  bot, cam, world = make_hardware(robot, camera, target, port=port, baudrate=baudrate, device=device, video=video,
                                  seed=seed, hw=hw)
  if goals_dir:       # a user's plan: images only (no arrows, generations or priors)
    route = {"goals": load_goals(goals_dir, hw), "target": target}
  else:
    route = plan_route(world.env, target) if world is not None else phantom_route(target)
  strategic = make_strategic(strategic, route, world, critic=getattr(bundle, "critic", None))
  bundle.policy.warmup()          # compile before the watchdog and the first command, not during them
  _warm_critic(bundle, route, int(bundle.manifest["context_size"]) + 1)
  estop = EStop()
  safety = SafetyLayer(SafetyLimits(), estop)
  tree_id = world.tree.tree_id if world is not None else ""
  recorder = Recorder(record_dir, domain=domain or "phantom", tree_id=tree_id, target=target, source="runtime",
                      extra={"bundle": bundle.path, "bundle_sha256": bundle.manifest["manifest_sha256"],
                             "robot": robot, "camera": camera, "dwell_s": dwell})
  clock = FakeClock() if (robot == "sim" and dwell == 0) else RealClock()
  loop = ControlLoop(bundle, bot, cam, route["goals"], strategic=strategic, dwell_s=dwell, clock=clock,
                     safety=safety, checker=FrameChecker(FrameCheckConfig(image_shape=tuple(bundle.image_shape))),
                     recorder=recorder, estop=estop, max_steps=max_steps, status=status, target=target,
                     arrow_views=route.get("arrow_views"), subgoal_generations=route.get("subgoal_generations"),
                     terminal_generation=route.get("terminal_generation", 0),
                     history_len=int(bundle.manifest["context_size"]) + 1)
  try:
    with SignalEStop(estop), _key_estop(estop, key_estop):
      summary = loop.run()
  finally:
    cam.close()
    bot.close()
  if json_out:
    print(json.dumps(summary), file=stream, flush=True)
  else:
    print(f"{'reached' if summary['reached'] else 'not reached'} {target}: {summary['actions']} actions, "
          f"max generation {summary['max_generation']}, stop: {summary['stop_reason']}; "
          f"infer p50 {summary['latency_ms']['infer_p50']} ms; episode {summary['episode_dir']}", file=stream)
  if summary.get("aborted"):    # the CLI exits non-zero on it; the reason goes where an operator looks
    print(f"broncho run: aborted: {summary['stop_reason']} (robot stopped, recording {summary['episode_dir']})",
          file=sys.stderr)
  return summary


def _warm_critic(bundle, route: dict, history_len: int) -> None:
  """The exported critic compiles once per history length and candidate count (15 s on a loaded CPU: past the
  watchdog): call it for every history length the loop can pass, with the consensus's two candidates."""
  critic = getattr(bundle, "critic", None)
  if critic is None:
    return
  goal = np.asarray(route["goals"][0])
  steps = int(bundle.manifest.get("critic", {}).get("steps", 5)) if isinstance(bundle.manifest.get("critic"), dict) \
      else 5
  for n in range(1, history_len + 1):
    critic(np.repeat(goal[None], n, 0), np.zeros((2, steps), np.int32), goal)


def _key_estop(estop: EStop, enabled: bool | None):
  if enabled is None:
    enabled = sys.stdin is not None and sys.stdin.isatty()
  if not enabled:
    return contextlib.nullcontext()
  from broncho_jax.runtime.teleop import KeyEStop
  return KeyEStop(estop)


def teleop_session(robot: str = "sim", camera: str = "sim", target: str = "RB1", dwell: float = 3.0, *,
                   record_dir: str = DEFAULT_RECORD_DIR, port: str | None = None, baudrate: int = 115200,
                   device: int | str = 0, video: str | None = None, goals_dir: str | None = None, seed: int = 0,
                   domain: str = "phantom", keys=None, json_out: bool = False, stream=None) -> dict:
  """`broncho run --teleop`: keyboard flight (teleop.KEYMAP), recorded as an expert demonstration."""
  from broncho_jax.runtime.teleop import TerminalKeys, run_teleop
  stream = stream or sys.stdout
  hw = FRAME_HW
  bot, cam, world = make_hardware(robot, camera, target, port=port, baudrate=baudrate, device=device, video=video,
                                  seed=seed, hw=hw)
  if goals_dir:
    goals = load_goals(goals_dir, hw)
  else:
    goals = (plan_route(world.env, target) if world is not None else phantom_route(target))["goals"]
  recorder = Recorder(record_dir, domain=domain, tree_id=world.tree.tree_id if world is not None else "",
                      target=target, source="teleop", extra={"robot": robot, "camera": camera, "dwell_s": dwell})
  keys = keys if keys is not None else TerminalKeys()
  estop = EStop()
  clock = FakeClock() if (robot == "sim" and dwell == 0) else RealClock()
  print("teleop: w/s forward/backward, a/d left/right, r/f up/down, space switch, q quit, x e-stop",
        file=sys.stderr)
  try:
    with SignalEStop(estop):
      summary = run_teleop(bot, cam, goals, keys, recorder=recorder, safety=SafetyLayer(SafetyLimits(), estop),
                           dwell_s=dwell, clock=clock)
  finally:
    if hasattr(keys, "close"):
      keys.close()
    cam.close()
    bot.close()
  print(json.dumps(summary) if json_out else f"teleop: {summary['actions']} actions, stop: "
        f"{summary['stop_reason']}; episode {summary['episode_dir']}", file=stream)
  return summary
