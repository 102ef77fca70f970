"""The control loop: dwell window, subgoal switching, strategic decisions, safety refusals, stops."""
import json
import time

import numpy as np
import pytest

from broncho_jax import actions as A
from broncho_jax.runtime.loop import ControlLoop, Decision, FakeClock
from broncho_jax.runtime.recorder import Recorder
from broncho_jax.formats import recorded
from tests.runtime.conftest import varied_frames
from tests.runtime.fakes import ListCamera, LogRobot, ScriptedPolicy

F, W, L, R, U, D, S = range(7)
GOALS = varied_frames(3, seed=40)


def _loop(actions, *, clock=None, robot=None, frames=None, goals=GOALS, **kw):
  clock = clock or FakeClock()
  policy = ScriptedPolicy(actions, clock)
  camera = ListCamera(frames if frames is not None else varied_frames(40, seed=41), clock)
  robot = robot or LogRobot(clock)
  loop = ControlLoop(policy, robot, camera, goals, clock=clock, status=False, **kw)
  return loop, policy, camera, robot


def test_no_capture_or_inference_inside_the_dwell_window():
  seq = [F, F, L, S, F, U, F]
  loop, policy, camera, robot = _loop(seq, dwell_s=3.0, max_steps=len(seq))
  summary = loop.run()
  assert [int(a) for a in robot.executed] == seq
  for i, a in enumerate(seq[:-1]):
    sent, next_read, next_infer = robot.exec_times[i], camera.read_times[i + 1], policy.calls[i + 1]["t"]
    if a == S:          # a switch moves nothing: the next cycle follows at once
      assert next_read == sent
    else:
      assert next_read >= sent + 3.0 and next_infer >= sent + 3.0
  assert robot.heartbeats >= 3 * (len(seq) - 1)      # the link is checked (1 s period) during each window
  assert summary["duration_s"] == 3.0 * sum(a != S for a in seq)     # every motion, the last one too


def test_switch_advances_the_goal_and_the_last_switch_ends_the_run():
  seq = [F, S, F, F, S, S, F]
  loop, policy, _, robot = _loop(seq, dwell_s=0.0)
  summary = loop.run()
  assert [int(a) for a in robot.executed] == seq[:6]          # the third switch was past the last subgoal
  assert summary["finished"] and summary["reached"] and summary["actions"] == 6
  goal_index = [int(np.flatnonzero([np.array_equal(c["goal"], g) for g in GOALS])[0]) for c in policy.calls]
  assert goal_index == [0, 0, 1, 1, 1, 2]
  assert [c["goal_changed"] for c in policy.calls] == [True, False, True, False, False, True]


class _Strategic:
  """Proposes RIGHT at even cycles, defers to the reactive action at odd ones, and says "no action" (None) at
  cycle 5 and 6, as the paper's strategic agent does while an LLM query runs."""

  def __init__(self):
    self.contexts, self.resets = [], 0

  def reset(self):
    self.resets += 1

  def step(self, ctx):
    self.contexts.append(ctx)
    if ctx.step == 5:
      return Decision(None, "hold", {"pending": True})
    if ctx.step == 6:   # the answer came: its latency is what the robot waited (simulated, not slept)
      return Decision(None, "hold", {"plan": [R], "llm_latency_s": 42.25})
    return Decision(R, "llm", {"why": "test"}) if ctx.step % 2 == 0 else Decision(ctx.reactive_action, "reactive")


def test_strategic_decisions_are_executed_as_returned_and_none_moves_nothing(tmp_path):
  strategic = _Strategic()
  rec = Recorder(str(tmp_path), "ep", domain="phantom")
  clock = FakeClock()
  loop, policy, _, robot = _loop([F] * 10, clock=clock, strategic=strategic, dwell_s=0.0, max_steps=6,
                                 recorder=rec, strategic_hold_s=0.5, target="RB1", terminal_generation=5)
  summary = loop.run()
  # cycles 1..8: F R F R (5, 6: no action) F R -> 6 executed
  assert [int(a) for a in robot.executed] == [F, R, F, R, F, R]
  assert summary["sources"] == {"reactive": 3, "llm": 3} and summary["no_action_cycles"] == 2
  assert summary["duration_s"] == 1.0 and strategic.resets == 1     # two 0.5 s looks, no dwell (0 s)
  assert summary["llm_wait_s"] == 42.25            # what the demo's report reads as the time waiting for the LLM
  assert summary["max_generation"] == -1           # a robot that cannot tell (not the simulator)
  ctx = strategic.contexts[3]
  assert ctx.reactive_action == F and list(ctx.topk[:1]) == [F] and ctx.target == "RB1"
  assert ctx.terminal_generation == 5 and ctx.history_frames.shape == (4, 64, 85, 3)
  np.testing.assert_array_equal(ctx.history_frames[-1], ctx.frame)
  ep = recorded.read_episode(summary["episode_dir"])
  assert ep["action"].tolist() == [F, R, F, R, F, R]


def test_the_project_strategic_agent_plugs_in():
  from broncho_jax.agents import StrategicAgent
  agent = StrategicAgent()          # no preop route, no LLM: the consensus passes the reactive action through
  loop, _, _, robot = _loop([F, L, U], strategic=agent, dwell_s=0.0, max_steps=3)
  summary = loop.run()
  assert [int(a) for a in robot.executed] == [F, L, U] and summary["sources"] == {"reactive": 3}
  assert [e["source"] for e in agent.log] == ["reactive"] * 3


def test_safety_refuses_the_bend_past_the_limit_and_stops_after_repeated_refusals():
  loop, _, _, robot = _loop([L] * 40, dwell_s=0.0, max_refusals=3)
  summary = loop.run()
  assert len(robot.executed) == 23          # 23 x 9 = 207 deg; a 24th would reach -216 < -210
  assert summary["refusals"] == 3 and summary["stop_reason"].startswith("safety: 3 refusals in a row")


def test_link_loss_stops_the_robot_and_reports():
  clock = FakeClock()
  robot = LogRobot(clock, fail_at=2)
  loop, _, _, _ = _loop([F] * 10, clock=clock, robot=robot, dwell_s=0.0)
  summary = loop.run()
  assert len(robot.executed) == 2 and summary["stop_reason"].startswith("link lost")
  assert robot.stops and robot.stops[0].startswith("link lost")
  assert not summary["reached"]


def test_watchdog_stops_the_robot_while_the_loop_hangs():
  class HangingCamera(ListCamera):
    def read(self):
      if self.reads == 2:
        time.sleep(0.6)        # a driver that blocks: the loop cannot stop the robot itself
      return super().read()

  clock = FakeClock()
  robot = LogRobot(clock)
  policy = ScriptedPolicy([F])
  loop = ControlLoop(policy, robot, HangingCamera(varied_frames(5, 1), clock), GOALS, clock=clock, dwell_s=0.0,
                     watchdog_s=0.2, status=False)
  summary = loop.run()
  assert robot.stops and robot.stops[0].startswith("watchdog")
  assert summary["stop_reason"].startswith("watchdog") and len(robot.executed) == 2


def test_device_refusals_are_logged_not_counted():
  clock = FakeClock()
  robot = LogRobot(clock, refuse={A.Action.UP})
  loop, _, _, _ = _loop([U, U, U], clock=clock, robot=robot, dwell_s=0.0, max_refusals=3)
  summary = loop.run()
  assert robot.executed == [] and summary["actions"] == 0 and summary["stop_reason"].startswith("robot: 3")


def test_the_estop_key_stops_an_autonomous_run():
  from broncho_jax.runtime.loop import RealClock
  from broncho_jax.runtime.safety import EStop
  from broncho_jax.runtime.teleop import KeyEStop

  class Keys:
    def __init__(self):
      self.n = 0

    def get(self, timeout_s):
      self.n += 1
      time.sleep(0.01)
      return "x" if self.n == 10 else ("w" if self.n % 2 else None)    # other keys do nothing here

  estop = EStop()
  loop, _, _, robot = _loop([F] * 1000, clock=RealClock(), dwell_s=0.02, max_steps=1000, estop=estop)
  with KeyEStop(estop, Keys(), poll_s=0.01):
    summary = loop.run()
  assert summary["stop_reason"] == "e-stop: key" and robot.stops == ["e-stop: key"]
  assert 0 < summary["actions"] < 1000


class _RaisingCamera(ListCamera):
  """A driver that fails mid-run (USB reset, decoder error): the 3rd read raises."""

  def read(self):
    if self.reads == 2:
      raise RuntimeError("camera driver: device reset")
    return super().read()


def _assert_aborted(summary, robot, loop, why):
  assert summary["aborted"] and why in summary["stop_reason"] and summary["stop_reason"].startswith("error:")
  assert robot.stops == [summary["stop_reason"]]             # STOP went out, once, from the latched e-stop
  assert loop.estop.triggered and loop.estop.reason == summary["stop_reason"]
  assert loop.safety.in_flight is None and not loop.safety.check(F).ok


def test_an_exception_in_the_loop_stops_the_robot_and_closes_the_recording_as_aborted(tmp_path):
  clock = FakeClock()
  robot = LogRobot(clock)
  rec = Recorder(str(tmp_path), "ep", domain="phantom")
  loop = ControlLoop(ScriptedPolicy([F]), robot, _RaisingCamera(varied_frames(5, 1), clock), GOALS, clock=clock,
                     dwell_s=0.0, recorder=rec, status=False)
  summary = loop.run()
  _assert_aborted(summary, robot, loop, "RuntimeError: camera driver: device reset")
  assert len(robot.executed) == 2 and summary["actions"] == 2
  meta = recorded.read_metadata(summary["episode_dir"])        # complete (episode.json), marked aborted
  assert meta["num_steps"] == 2 and meta["extra"]["aborted"] == summary["stop_reason"]
  assert meta["extra"]["summary"]["aborted"] is True
  with open(tmp_path / "ep" / "runtime.jsonl") as f:
    kinds = [json.loads(line)["type"] for line in f]
  assert kinds[-3:] == ["aborted", "stop", "summary"]


class _BadStrategic:
  def __init__(self, decision):
    self.decision, self.calls = decision, 0

  def step(self, ctx):
    self.calls += 1
    return Decision(F, "reactive") if self.calls == 1 else self.decision


@pytest.mark.parametrize("decision,why", [(Decision("sideways"), "unknown action name 'sideways'"),
                                          (Decision(3.5), "unknown action 3.5"),
                                          ("left", "not a Decision"), (None, "not a Decision")])
def test_a_strategic_plugin_that_returns_a_non_action_stops_the_robot(decision, why):
  """A bare value (or None) is not a Decision either: read as "no action" it would hold the run for minutes."""
  loop, _, _, robot = _loop([F] * 5, strategic=_BadStrategic(decision), dwell_s=0.0)
  summary = loop.run()
  _assert_aborted(summary, robot, loop, why)
  assert len(robot.executed) == 1


def test_a_driver_error_mid_command_stops_the_robot():
  class BrokenRobot(LogRobot):
    def execute(self, action):
      if len(self.executed) == 1:
        raise OSError("ioctl failed")
      return super().execute(action)

  clock = FakeClock()
  robot = BrokenRobot(clock)
  loop, _, _, _ = _loop([F] * 5, clock=clock, robot=robot, dwell_s=0.0)
  summary = loop.run()
  _assert_aborted(summary, robot, loop, "OSError: ioctl failed")
