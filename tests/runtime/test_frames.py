"""Frame checks: every kind of bad frame is caught, and the loop holds on it (no inference, no motion)."""
import time

import numpy as np
import pytest

from broncho_jax.runtime.frames import FrameCheckConfig, FrameChecker
from broncho_jax.runtime.loop import ControlLoop, FakeClock
from tests.runtime.conftest import varied_frames
from tests.runtime.fakes import ListCamera, LogRobot, ScriptedPolicy

GOOD = varied_frames(6, seed=3)


def _bad_frames():
  dark = np.full((64, 85, 3), 5, np.uint8)
  flat = np.full((64, 85, 3), 128, np.uint8)
  white = np.full((64, 85, 3), 255, np.uint8)
  glare = np.random.default_rng(0).integers(250, 256, (64, 85, 3)).astype(np.uint8)   # blown out, with noise
  nan = GOOD[0].astype(np.float32) / 255
  nan[3, 4, 0] = np.nan
  return {"blank": [dark, flat], "saturated": [white, glare], "nan": [nan],
          "wrong_dtype": [GOOD[0].astype(np.float32) / 255, GOOD[0].astype(np.int32)],
          "wrong_shape": [GOOD[0][:, :64], GOOD[0].mean(-1).astype(np.uint8), np.zeros((64, 85, 4), np.uint8)],
          "missing": [None]}


@pytest.mark.parametrize("reason", list(_bad_frames()))
def test_each_bad_frame_is_named(reason):
  for frame in _bad_frames()[reason]:
    problem = FrameChecker().check(frame, time.monotonic())
    assert problem is not None and problem.reason == reason, (reason, problem)


def test_good_frames_pass_and_stale_ones_do_not():
  c = FrameChecker()
  t = time.monotonic()
  for i, f in enumerate(GOOD):
    assert c.check(f, t + i * 1e-3, now=t) is None
  assert c.check(GOOD[-1], t + 1.0, now=t + 1.0).reason == "stale"          # bit-identical repeat
  assert c.check(GOOD[0], t + 0.5, now=t + 1.0).reason == "stale"           # timestamp went backwards
  assert "old" in c.check(GOOD[1], t + 2.0, now=t + 5.0).detail             # 3 s old
  assert FrameChecker(FrameCheckConfig(max_age_s=None)).check(GOOD[1], 0.0, now=1e9) is None


@pytest.mark.parametrize("stamp", [float("nan"), float("inf"), float("-inf")])
def test_a_non_finite_timestamp_is_refused(stamp):
  """NaN compares false with everything: it passed both the ordering and the age check, and once kept as the
  last timestamp it switched the ordering check off for the frames after it."""
  c = FrameChecker()
  t = time.monotonic()
  assert c.check(GOOD[0], t, now=t) is None
  problem = c.check(GOOD[1], stamp, now=t)
  assert problem is not None and problem.reason == "stale" and "timestamp" in problem.detail
  assert c.check(GOOD[2], t - 0.5, now=t).reason == "stale"     # the ordering check still works after it
  assert c.check(GOOD[3], t + 0.1, now=t + 0.1) is None


def test_loop_holds_on_bad_frames_and_acts_only_on_good_ones():
  bad = [b for frames in _bad_frames().values() for b in frames]
  # good, bad..., good, the same good frame again (stale), good
  stream = [GOOD[0]] + bad + [GOOD[1], GOOD[1], GOOD[2]]
  clock = FakeClock()
  policy, robot = ScriptedPolicy([0]), LogRobot(clock)
  loop = ControlLoop(policy, robot, ListCamera(stream, clock), GOOD[3:5], dwell_s=0.0, clock=clock,
                     max_steps=3, status=False)
  summary = loop.run()
  assert len(robot.executed) == 3 == summary["actions"]
  assert summary["holds"] == len(bad) + 1          # every bad frame and the stale repeat
  # The policy saw only the good frames, in order: no bad frame was ever inferred on.
  seen = [c["frame"] for c in policy.calls]
  assert len(seen) == 3
  for got, want in zip(seen, [GOOD[0], GOOD[1], GOOD[2]]):
    np.testing.assert_array_equal(got, want)


def test_a_camera_that_stays_bad_stops_the_run_without_motion():
  clock = FakeClock()
  robot = LogRobot(clock)
  loop = ControlLoop(ScriptedPolicy([0]), robot, ListCamera([np.zeros((64, 85, 3), np.uint8)], clock),
                     GOOD[:2], dwell_s=3.0, clock=clock, max_holds=7, status=False)
  summary = loop.run()
  assert robot.executed == [] and summary["actions"] == 0 and summary["holds"] == 7
  assert summary["stop_reason"].startswith("camera: 7 consecutive bad frames")
