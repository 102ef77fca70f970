"""End to end in the simulator: `run_bundle` flies an exported bundle, records the episode, and the data pipeline
trains on it; with the simulator's expert as the strategic agent the same loop reaches the target; keyboard
teleoperation records a demonstration the same way."""
import io
import json
import os

import numpy as np
import pytest

from broncho_jax import actions as A
from broncho_jax.runtime import ControlLoop, Decision, load_bundle, run_bundle
from broncho_jax.runtime.cameras import SimCamera
from broncho_jax.runtime.loop import FakeClock
from broncho_jax.runtime.recorder import RUNTIME_LOG, Recorder
from broncho_jax.runtime.robots import SimRobot, SimWorld
from broncho_jax.runtime.run import teleop_session
from broncho_jax.runtime.teleop import ScriptedKeys
from broncho_jax.formats import recorded
from broncho_jax.sim import planner
from data_pipeline import build, pipeline


def test_run_bundle_records_an_episode_the_pipeline_reads(mem_bundle, tmp_path, capsys):
  out = io.StringIO()
  summary = run_bundle(mem_bundle, robot="sim", camera="sim", target="RB1", dwell=0, json_out=True, max_steps=5,
                       record_dir=str(tmp_path / "rec"), stream=out)
  line = json.loads(out.getvalue().strip().splitlines()[-1])
  assert list(line)[:4] == ["reached", "actions", "max_generation", "episode_dir"]
  assert line == json.loads(json.dumps(summary))
  assert line["actions"] == 5 and line["reached"] is False
  assert line["holds"] == 0, "simulated frames must pass the frame checks"
  err = capsys.readouterr().err
  assert "\r" in err and "step    5 |" in err                  # the live status line
  ep = recorded.read_episode(line["episode_dir"])
  assert len(ep["action"]) == 5 and ep["target"] == "RB1" and ep["source"] == "runtime"
  # Five steps (10 mm at most) from the start stay in the trachea, generation 0, on every route.
  assert line["max_generation"] == 0 and ep["generation"].tolist() == [0] * 5
  assert ep["observation/image"].shape == (5, 64, 85, 3)
  pose = ep["observation/pose"]      # unit quaternions, and no step moves the tip more than one 2 mm translation
  np.testing.assert_allclose(np.linalg.norm(pose[:, 3:], axis=1), 1.0, atol=1e-5)
  assert (np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1) <= 2.0 + 1e-3).all()
  with open(os.path.join(line["episode_dir"], RUNTIME_LOG)) as f:
    log = [json.loads(x) for x in f]
  steps = [e for e in log if e["type"] == "step"]
  assert [e["action"] for e in steps] == [recorded.A.Action(a).name.lower() for a in ep["action"]]
  assert all(e["source"] == "reactive" and e["timings_ms"]["infer"] > 0 and len(e["logits"]) == 7 for e in steps)
  with open(os.path.join(line["episode_dir"], "episode.json")) as f:
    assert json.load(f)["extra"]["summary"]["actions"] == 5
  # `broncho data build --dataset user --source DIR`, then the training pipeline reads it.
  built = build.build_user(str(tmp_path / "rec"), str(tmp_path / "data"))
  assert built["instances"] == 5
  cfg = pipeline.default_config()
  cfg.mixture = [{"name": "user", "path": built["path"], "weight": 1.0}]
  cfg.batch_size, cfg.history = 8, 1
  batch = next(iter(pipeline.make_pipeline(cfg, train=False, split="all")))
  assert batch["obs"].shape == (8, 2, 64, 85, 3) and batch["valid"].sum() == 5
  np.testing.assert_array_equal(batch["action"][batch["valid"]], ep["action"])


class SimExpert:
  """The simulator's expert oracle as the strategic agent (what a perfect long-term agent would say)."""

  def __init__(self, world):
    self.world = world

  def step(self, ctx):
    return Decision(int(self.world.env.expert().action), "expert")


@pytest.fixture(scope="module")
def bundle(mem_bundle):
  return load_bundle(mem_bundle)


def test_the_loop_plumbing_with_the_oracle_in_place_of_the_policy(bundle, tmp_path):
  """The oracle decides every action (the bundle's logits are ignored): proves the loop, robot, camera, recorder
  and summary carry a whole flight to the target, not that a policy flies one."""
  world = SimWorld("RB1")
  plan = world.env.plan
  terminal = world.tree.branches[plan.terminal_branch].generation
  rec = Recorder(str(tmp_path), "expert", domain="phantom", target="RB1")
  loop = ControlLoop(bundle, SimRobot(world), SimCamera(world), world.goals, strategic=SimExpert(world),
                     dwell_s=0.0, clock=FakeClock(), recorder=rec, max_steps=400, status=False)
  summary = loop.run()
  assert summary["reached"] and summary["finished"], summary
  assert summary["max_generation"] == terminal and summary["sources"] == {"expert": summary["actions"]}
  ep = recorded.read_episode(summary["episode_dir"])
  assert len(ep["action"]) == summary["actions"] and ep["subgoal_index"][-1] == plan.num_subgoals - 1
  final = np.linalg.norm(np.asarray(world.env.state.position) - plan.subgoal_positions[-1])
  assert final <= 4.0


class Always:
  def __init__(self, action):
    self.action = action

  def step(self, ctx):
    return Decision(self.action, "script")


def test_max_generation_counts_only_the_planned_route(bundle):
  """`broncho run`'s max_generation is the eval harness's (sim.planner.route_generation): a tip that strays
  into a deeper branch off the route has not reached that generation (a failed RB1 flight once reported 9)."""
  from broncho_jax.sim import kinematics, pose as pose_lib
  world = SimWorld("RB1")
  stray = world.env.plan_for("LB10")
  pts, branch = np.asarray(stray.path.points), np.asarray(stray.path.branch)[: int(stray.path.count)]
  k = int(np.flatnonzero(branch == stray.terminal_branch).mean())      # mid-way down LB10's own segment
  world.env.state = kinematics.initial_state(pts[k], pose_lib.look_rotation(pts[k + 3] - pts[k]))
  world.stepped(world.env.observe())
  robot = SimRobot(world)
  deep = world.tree.branches[stray.terminal_branch].generation
  assert stray.terminal_branch not in world.env.plan.route and robot.generation() == deep >= 4
  loop = ControlLoop(bundle, robot, SimCamera(world), world.goals, strategic=Always(A.Action.LEFT), dwell_s=0.0,
                     clock=FakeClock(), max_steps=3, status=False)
  summary = loop.run()
  assert summary["actions"] == 3 and robot.generation() == deep     # bends: the tip stayed where it was
  assert summary["max_generation"] == 0                             # the start: nothing on the route since
  assert robot.route_generation() is None and planner.route_generation(world.tree, world.env.plan.route,
                                                                       world.env.branch_id()) is None


def test_keyboard_teleop_records_a_demonstration(tmp_path):
  keys = ScriptedKeys(["w", "w", "z", "d", "r", " ", "w", "q"])     # z is no command
  out = io.StringIO()
  summary = teleop_session("sim", "sim", "RB2", dwell=0.0, record_dir=str(tmp_path), keys=keys, json_out=True,
                           stream=out)
  assert json.loads(out.getvalue().splitlines()[-1]) == summary
  assert summary["stop_reason"] == "operator quit" and summary["actions"] == 6
  ep = recorded.read_episode(summary["episode_dir"])
  assert ep["action"].tolist() == [0, 0, 3, 4, 6, 0] and ep["source"] == "teleop" and ep["target"] == "RB2"
  assert ep["subgoal_index"].tolist() == [0, 0, 0, 0, 0, 1]


def test_broncho_run_stops_the_robot_and_exits_non_zero_when_the_loop_raises(mem_bundle, tmp_path, monkeypatch,
                                                                             capsys):
  """`broncho run` with a camera that fails mid-flight: STOP (latched), the recording closed as aborted, and a
  non-zero exit status with the reason."""
  from broncho_jax import cli
  from broncho_jax.runtime import run

  class FailingCamera:
    def __init__(self, camera):
      self.camera, self.reads = camera, 0

    def read(self):
      self.reads += 1
      if self.reads == 3:
        raise RuntimeError("camera driver: device reset")
      return self.camera.read()

    def close(self):
      self.camera.close()

  made, real = {}, run.make_hardware

  def hardware(*args, **kw):
    bot, cam, world = real(*args, **kw)
    made["robot"] = bot
    return bot, FailingCamera(cam), world

  monkeypatch.setattr(run, "make_hardware", hardware)
  rc = cli.main(["run", "--bundle", mem_bundle, "--dwell", "0", "--max-steps", "5", "--record-dir",
                 str(tmp_path / "rec"), "--json", "--no-status"])
  out, err = capsys.readouterr()
  summary = json.loads(out.strip().splitlines()[-1])
  assert rc != 0 and summary["aborted"] and summary["actions"] == 2
  assert summary["stop_reason"] == "error: RuntimeError: camera driver: device reset"
  assert f"aborted: {summary['stop_reason']}" in err
  assert made["robot"].stopped == summary["stop_reason"]          # the e-stop reached the robot
  meta = recorded.read_metadata(summary["episode_dir"])
  assert meta["num_steps"] == 2 and meta["extra"]["aborted"] == summary["stop_reason"]
