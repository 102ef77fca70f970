"""The safety layer: no command sequence ever leaves the limits; watchdog, e-stop and one-command-in-flight."""
import os
import signal
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from broncho_jax import actions as A
from broncho_jax.runtime.safety import EStop, SafetyLayer, SafetyLimits, SignalEStop, Watchdog

LIMITS = SafetyLimits(insertion_range_mm=(0.0, 40.0), max_actions=10_000)
# Reference kinematics of the counters, written out per action: (axis, degrees) or millimetres.
BEND = {2: (0, -9.0), 3: (0, 9.0), 4: (1, 9.0), 5: (1, -9.0)}
TRANSLATE = {0: 2.0, 1: -2.0}

commands = st.lists(st.integers(0, 6), max_size=400)


def _within(bend, depth, limits=LIMITS):
  lo, hi = limits.bending_range_deg
  dlo, dhi = limits.insertion_range_mm
  return bool(np.all(bend >= lo) and np.all(bend <= hi) and dlo <= depth <= dhi)


@settings(max_examples=150, deadline=None)
@given(commands)
def test_no_command_sequence_leaves_the_limits_and_nothing_in_range_is_refused(seq):
  s = SafetyLayer(LIMITS)
  bend, depth = np.zeros(2), 0.0
  for a in seq:
    nb, nd = bend.copy(), depth
    if a in BEND:
      nb[BEND[a][0]] += BEND[a][1]
    nd += TRANSLATE.get(a, 0.0)
    verdict = s.begin(a)
    assert verdict.ok == _within(nb, nd), (a, bend, depth, verdict)
    if verdict.ok:
      s.complete(a)
      bend, depth = nb, nd
    assert _within(s.bend_deg, s.insertion_mm)
    np.testing.assert_allclose(s.bend_deg, bend)
    assert s.insertion_mm == pytest.approx(depth)
  assert not s.estop.triggered


@settings(max_examples=100, deadline=None)
@given(commands, st.lists(st.floats(0.0, 2.0), min_size=1, max_size=400),
       st.lists(st.floats(0.0, 1.0), min_size=1, max_size=400))
def test_limits_hold_when_the_robot_reports_its_own_state(seq, moved, relax):
  """The simulator blocks translations at the wall (moved < 2 mm) and relaxes the articulation when advancing;
  the layer adopts the reports and still never lets a command out of the limits."""
  s = SafetyLayer(LIMITS)
  for i, a in enumerate(seq):
    if not s.begin(a).ok:
      continue
    bend, _ = s.predict(a)
    report = {"moved_mm": moved[i % len(moved)]}
    if a == 0:
      bend = bend * relax[i % len(relax)]
    report["bend_deg"] = bend.tolist()
    s.complete(a, report)
    assert _within(s.bend_deg, s.insertion_mm)
  assert not s.estop.triggered


def test_a_report_outside_the_limits_trips_the_estop():
  s = SafetyLayer(LIMITS)
  assert s.begin(A.Action.LEFT).ok
  s.complete(A.Action.LEFT, {"bend_deg": [-250.0, 0.0]})
  assert s.estop.triggered and "outside the limits" in s.estop.reason
  assert not s.check(A.Action.FORWARD).ok


@pytest.mark.parametrize("report", [{"bend_deg": [float("nan"), float("nan")]}, {"bend_deg": [0.0, float("inf")]},
                                    {"insertion_mm": float("nan")}, {"moved_mm": float("nan")}])
def test_a_non_finite_report_trips_the_estop(report):
  """NaN compares false with every limit: adopted silently, it would switch the limits off for good."""
  s = SafetyLayer(LIMITS)
  assert s.begin(A.Action.FORWARD).ok
  s.complete(A.Action.FORWARD, report)
  assert s.estop.triggered and "not finite" in s.estop.reason
  assert not s.check(A.Action.LEFT).ok


def test_a_refused_command_that_reports_the_state_is_adopted_not_counted():
  """A device that failed after it started moving (ERR after ACK) reports where it is: the layer adopts it."""
  s = SafetyLayer(LIMITS)
  assert s.begin(A.Action.LEFT).ok
  s.complete(A.Action.LEFT, {"bend_deg": [-4.5, 0.0]}, executed=False)
  assert s.bend_deg.tolist() == [-4.5, 0.0] and s.actions == 0 and s.in_flight is None
  assert s.begin(A.Action.FORWARD).ok
  s.complete(A.Action.FORWARD, {"moved_mm": 0.5}, executed=False)
  assert s.insertion_mm == 0.5 and s.actions == 0
  assert s.begin(A.Action.RIGHT).ok
  s.complete(A.Action.RIGHT, {}, executed=False)               # refused before any motion: nothing changes
  assert s.bend_deg.tolist() == [-4.5, 0.0] and not s.estop.triggered
  assert s.begin(A.Action.LEFT).ok
  s.complete(A.Action.LEFT, {"bend_deg": [-300.0, 0.0]}, executed=False)
  assert s.estop.triggered and "outside the limits" in s.estop.reason


def test_check_refuses_a_non_finite_state():
  s = SafetyLayer(LIMITS)
  s.bend_deg[0] = np.nan         # however it got there
  verdict = s.check(A.Action.LEFT)
  assert not verdict.ok and "not finite" in verdict.reason and s.estop.triggered
  s = SafetyLayer(LIMITS)
  s.insertion_mm = float("inf")
  assert not s.check(A.Action.FORWARD).ok and s.estop.triggered


@pytest.mark.parametrize("field,value", [
    ("bending_range_deg", (float("nan"), 130.0)), ("bending_range_deg", (130.0, -210.0)),
    ("bending_range_deg", (10.0, 130.0)), ("bending_range_deg", (-210.0,)),
    ("bend_step_deg", 0.0), ("bend_step_deg", -9.0), ("bend_step_deg", float("nan")),
    ("translation_step_mm", float("inf")), ("translation_step_mm", 0.0),
    ("insertion_range_mm", (0.0, float("nan"))), ("insertion_range_mm", (40.0, 40.0)),
    ("max_actions", 0), ("max_actions", 2.5), ("max_actions", True), ("max_consecutive_contacts", 0),
    ("watchdog_s", 0.0), ("watchdog_s", float("nan"))])
def test_limits_are_validated(field, value):
  with pytest.raises(ValueError, match=rf"SafetyLimits\.{field}"):
    SafetyLimits(**{field: value})


def test_repeated_wall_contacts_trip_the_estop():
  s = SafetyLayer(SafetyLimits(max_consecutive_contacts=4))
  for contact in [True, True, True, False, True, True, True]:     # the free move resets the count
    assert s.begin(A.Action.FORWARD).ok
    s.complete(A.Action.FORWARD, {"contact": contact, "moved_mm": 0.0 if contact else 2.0})
  assert not s.estop.triggered
  assert s.begin(A.Action.FORWARD).ok
  s.complete(A.Action.FORWARD, {"contact": True, "moved_mm": 0.0})
  assert s.estop.triggered and "4 wall contacts in a row" in s.estop.reason


def test_one_command_in_flight_and_the_action_budget():
  s = SafetyLayer(SafetyLimits(max_actions=3))
  assert s.begin(A.Action.FORWARD).ok
  second = s.begin(A.Action.FORWARD)
  assert not second.ok and "in flight" in second.reason
  s.complete(A.Action.FORWARD)
  for _ in range(2):
    assert s.begin(A.Action.FORWARD).ok
    s.complete(A.Action.FORWARD)
  budget = s.check(A.Action.SWITCH)
  assert not budget.ok and "budget" in budget.reason
  refused = SafetyLayer()
  assert refused.begin(A.Action.BACKWARD).ok is False      # behind the start pose
  assert refused.begin("sideways").reason.startswith("invalid command")


def test_estop_latches_and_runs_callbacks_once():
  e, calls = EStop(), []
  e.on_trigger(calls.append)
  e.on_trigger(lambda r: 1 / 0)           # a failing callback does not stop the others
  e.on_trigger(calls.append)
  e.trigger("key")
  e.trigger("again")
  assert e.triggered and e.reason == "key" and calls == ["key", "key"]


def test_watchdog_trips_only_without_kicks():
  e = EStop()
  w = Watchdog(e, timeout_s=0.3, poll_s=0.01).start()
  time.sleep(0.5)               # the first cycle (compilation) is not timed: armed by its first kick
  assert not e.triggered
  for _ in range(10):
    time.sleep(0.05)
    w.kick()
  assert not e.triggered
  time.sleep(0.6)
  w.close()
  assert e.triggered and e.reason.startswith("watchdog")


def test_sigint_triggers_the_estop_instead_of_killing():
  e = EStop()
  previous = signal.getsignal(signal.SIGINT)
  with SignalEStop(e):
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(100):
      if e.triggered:
        break
      time.sleep(0.01)
  assert e.triggered and "SIGINT" in e.reason
  assert signal.getsignal(signal.SIGINT) is previous
