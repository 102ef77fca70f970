"""The safety layer: limits, watchdog and e-stop, enforced whatever the policy (or the operator) asks.

It knows nothing about models. Before a command goes to the robot, `check(action)` predicts where the
command would leave the articulation and the insertion depth and refuses anything outside the limits:
  - each bending axis (horizontal: left -/right +; vertical: down -/up +) inside the actuator range
    [-210, 130] deg, moved 9 deg per bend;
  - insertion depth (mm advanced since the start) inside `insertion_range_mm`: never retract behind the
    start pose, never advance past the working length;
  - at most `max_actions` commands per episode;
  - exactly one command in flight: `begin` refuses a second command before `complete` reports the first
    done (the paper's "no command accumulation");
  - `max_consecutive_contacts` translations in a row that the wall blocked (reported by the robot) trip the
    e-stop: a policy that keeps pushing into the mucosa is exactly what the dwell window exists to prevent.
After the motion, `complete(action, report)` integrates the command, or adopts the robot's own measured
articulation/insertion when it reports them (the device is the truth: e.g. the simulator relaxes the
articulation as the shaft follows the tip); a report outside the limits trips the e-stop, because the
device then disagrees with what was allowed, and so does a non-finite one (NaN compares false with every
limit: adopted silently it would switch the limits off); `check` refuses and stops on a non-finite state.
`SafetyLimits` refuses non-finite, reversed or empty limits (ValueError naming the field).

`EStop` latches a stop from any source (key, SIGINT/SIGTERM, watchdog, link loss); `Watchdog` trips it
when no cycle completes within its timeout (a hung camera, driver or inference must not leave a motor
running unsupervised).
"""
from __future__ import annotations

import dataclasses
import math
import signal
import threading
import time
from typing import Callable

import numpy as np

from broncho_jax import actions as A

# Per bend action: (axis, sign). Axis 0 horizontal (right +), axis 1 vertical (up +), as sim/kinematics.py.
_BEND_AXIS = {A.Action.LEFT: (0, -1.0), A.Action.RIGHT: (0, 1.0), A.Action.UP: (1, 1.0), A.Action.DOWN: (1, -1.0)}


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
  bending_range_deg: tuple[float, float] = A.BENDING_RANGE_DEG
  bend_step_deg: float = A.BEND_STEP_DEG
  translation_step_mm: float = A.TRANSLATION_STEP_MM
  insertion_range_mm: tuple[float, float] = (0.0, 400.0)
  max_actions: int = 1500
  max_consecutive_contacts: int = 12   # translations the wall blocked in a row: the tip is pushing on tissue
  watchdog_s: float = 15.0

  def __post_init__(self):
    # A NaN bound or step compares false with everything and so switches its limit off; a reversed range or
    # one without the start pose (0) refuses every command or trips on the first report.
    for name in ("bending_range_deg", "insertion_range_mm"):
      r = getattr(self, name)
      if not (isinstance(r, (tuple, list)) and len(r) == 2 and all(_is_number(v) for v in r)
              and math.isfinite(r[0]) and math.isfinite(r[1]) and r[0] < r[1] and r[0] <= 0.0 <= r[1]):
        raise ValueError(f"SafetyLimits.{name} must be two finite numbers (lower, upper) with lower < upper "
                         f"and the start pose 0 inside, got {r!r}")
    for name in ("bend_step_deg", "translation_step_mm", "watchdog_s"):
      v = getattr(self, name)
      if not (_is_number(v) and math.isfinite(v) and v > 0):
        raise ValueError(f"SafetyLimits.{name} must be a finite number > 0, got {v!r}")
    for name in ("max_actions", "max_consecutive_contacts"):
      v = getattr(self, name)
      if not (isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) and v >= 1):
        raise ValueError(f"SafetyLimits.{name} must be an integer >= 1, got {v!r}")


def _is_number(v) -> bool:
  return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _finite(bend, depth) -> bool:
  return bool(np.all(np.isfinite(bend))) and math.isfinite(depth)


@dataclasses.dataclass(frozen=True)
class Verdict:
  ok: bool
  reason: str = ""


class EStop:
  """A latched stop: once triggered it stays triggered; callbacks (robot.stop) run on the first trigger."""

  def __init__(self):
    self._event = threading.Event()
    self.reason = ""
    self._callbacks: list[Callable[[str], None]] = []
    self._lock = threading.Lock()

  def on_trigger(self, fn: Callable[[str], None]) -> None:
    self._callbacks.append(fn)

  def trigger(self, reason: str) -> None:
    with self._lock:
      if self._event.is_set():
        return
      self.reason = reason
      self._event.set()
    for fn in self._callbacks:
      try:
        fn(reason)
      except Exception:  # noqa: BLE001 -- a failing stop callback must not prevent the others
        pass

  @property
  def triggered(self) -> bool:
    return self._event.is_set()


class SignalEStop:
  """Context manager: SIGINT (Ctrl-C) and SIGTERM trigger the e-stop instead of killing the process
  mid-command; the previous handlers come back on exit. Main thread only (a Python signal rule)."""

  def __init__(self, estop: EStop, signals=(signal.SIGINT, signal.SIGTERM)):
    self.estop, self.signals, self._previous = estop, signals, {}

  def __enter__(self) -> "SignalEStop":
    if threading.current_thread() is threading.main_thread():
      for s in self.signals:
        self._previous[s] = signal.signal(s, lambda num, frame: self.estop.trigger(
            f"e-stop: signal {signal.Signals(num).name}"))
    return self

  def __exit__(self, *exc) -> None:
    for s, h in self._previous.items():
      signal.signal(s, h)


class Watchdog:
  """Trips `estop` when `kick()` has not been called for `timeout_s` (a background thread checks).

  Armed by the first `kick()` after `start()`, i.e. once the first cycle completed: that cycle compiles what
  the bundle's warm-up could not (the simulator, a strategic agent's first query), which on a loaded machine
  took over 15 s; no command is outstanding before it, and every later cycle is guarded.
  """

  def __init__(self, estop: EStop, timeout_s: float, poll_s: float = 0.05):
    self.estop, self.timeout_s, self.poll_s = estop, float(timeout_s), poll_s
    self._last = time.monotonic()
    self._armed = False
    self._stop = threading.Event()
    self._thread: threading.Thread | None = None

  def kick(self) -> None:
    self._last = time.monotonic()
    self._armed = True

  def start(self) -> "Watchdog":
    self._last, self._armed = time.monotonic(), False
    self._thread = threading.Thread(target=self._run, name="broncho-watchdog", daemon=True)
    self._thread.start()
    return self

  def _run(self) -> None:
    while not self._stop.wait(self.poll_s):
      idle = time.monotonic() - self._last
      if self._armed and idle > self.timeout_s:
        self.estop.trigger(f"watchdog: no completed cycle for {idle:.1f} s (> {self.timeout_s:g} s)")
        return

  def close(self) -> None:
    self._stop.set()
    if self._thread is not None:
      self._thread.join(timeout=1.0)


class SafetyLayer:
  def __init__(self, limits: SafetyLimits = SafetyLimits(), estop: EStop | None = None):
    self.limits = limits
    self.estop = estop or EStop()
    self.bend_deg = np.zeros(2, np.float64)
    self.insertion_mm = 0.0
    self.actions = 0
    self.contacts_in_a_row = 0
    self.in_flight: A.Action | None = None

  # ---- prediction --------------------------------------------------------------------------------------
  def predict(self, action) -> tuple[np.ndarray, float]:
    """Articulation and insertion after `action`, as commanded (before the robot reports anything)."""
    a = A.parse_action(action)
    bend, depth = self.bend_deg.copy(), self.insertion_mm
    if a in _BEND_AXIS:
      axis, sign = _BEND_AXIS[a]
      bend[axis] += sign * self.limits.bend_step_deg
    elif a == A.Action.FORWARD:
      depth += self.limits.translation_step_mm
    elif a == A.Action.BACKWARD:
      depth -= self.limits.translation_step_mm
    return bend, depth

  def check(self, action) -> Verdict:
    try:
      a = A.parse_action(action)
    except ValueError as e:
      return Verdict(False, f"invalid command: {e}")
    if not _finite(self.bend_deg, self.insertion_mm):
      # Every comparison below would be false, i.e. every command allowed: the state is unknown, stop.
      self.estop.trigger(f"safety: articulation {self.bend_deg.tolist()} deg / insertion {self.insertion_mm} mm "
                         f"is not finite: the robot's state is unknown")
      return Verdict(False, f"state not finite ({self.estop.reason})")
    if self.estop.triggered:
      return Verdict(False, f"stopped ({self.estop.reason})")
    if self.in_flight is not None:
      return Verdict(False, f"{self.in_flight.name.lower()} still in flight: one command at a time")
    if self.actions >= self.limits.max_actions:
      return Verdict(False, f"action budget of {self.limits.max_actions} spent")
    bend, depth = self.predict(a)
    lo, hi = self.limits.bending_range_deg
    if np.any(bend < lo - 1e-9) or np.any(bend > hi + 1e-9):
      return Verdict(False, f"{a.name.lower()} would bend to {bend.tolist()} deg, outside [{lo:g}, {hi:g}]")
    dlo, dhi = self.limits.insertion_range_mm
    if not dlo - 1e-9 <= depth <= dhi + 1e-9:
      return Verdict(False, f"{a.name.lower()} would put the insertion at {depth:g} mm, outside "
                            f"[{dlo:g}, {dhi:g}]")
    return Verdict(True)

  # ---- execution bookkeeping -----------------------------------------------------------------------------
  def begin(self, action) -> Verdict:
    """Checks and marks `action` in flight; the caller sends it only if the verdict is ok."""
    verdict = self.check(action)
    if verdict.ok:
      self.in_flight = A.parse_action(action)
    return verdict

  def complete(self, action, report: dict | None = None, executed: bool = True) -> None:
    """The command finished (`executed` False: the robot refused it; it is not counted, and nothing moved
    unless the report says where the robot is: a device that failed part-way (ERR after ACK) reports its
    state, which is adopted and checked like any other)."""
    a = A.parse_action(action)
    if self.in_flight != a:
      raise RuntimeError(f"complete({a.name.lower()}) but {self.in_flight} is in flight")
    self.in_flight = None
    report = report or {}
    if executed:
      self.actions += 1
      bend, depth = self.predict(a)
    elif {"bend_deg", "insertion_mm", "moved_mm"} & set(report):
      bend, depth = self.bend_deg.copy(), self.insertion_mm
    else:
      return
    if "bend_deg" in report:
      bend = np.asarray(report["bend_deg"], np.float64).reshape(2)
    if a in A.TRANSLATION_ACTIONS and "moved_mm" in report:   # the wall may have blocked part of the step
      depth = self.insertion_mm + (1 if a == A.Action.FORWARD else -1) * float(report["moved_mm"])
    if "insertion_mm" in report:
      depth = float(report["insertion_mm"])
    self.bend_deg, self.insertion_mm = bend, depth
    if executed:
      self.contacts_in_a_row = self.contacts_in_a_row + 1 if report.get("contact", False) else 0
    if self.contacts_in_a_row >= self.limits.max_consecutive_contacts:
      self.estop.trigger(f"safety: {self.contacts_in_a_row} wall contacts in a row (the tip keeps pushing "
                         f"against the airway wall)")
    if not _finite(bend, depth):   # NaN passes every limit comparison below: it must stop, not slip through
      self.estop.trigger(f"robot reports articulation {bend.tolist()} deg / insertion {depth} mm: not finite, "
                         f"the robot's state is unknown")
      return
    lo, hi = self.limits.bending_range_deg
    dlo, dhi = self.limits.insertion_range_mm
    if np.any(bend < lo - 1e-6) or np.any(bend > hi + 1e-6) or not dlo - 1e-6 <= depth <= dhi + 1e-6:
      self.estop.trigger(f"robot reports articulation {bend.tolist()} deg / insertion {depth:g} mm, outside "
                         f"the limits")

  def reset_episode(self) -> None:
    self.bend_deg[:] = 0.0
    self.insertion_mm, self.actions, self.in_flight, self.contacts_in_a_row = 0.0, 0, None, 0
