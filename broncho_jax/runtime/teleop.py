"""Keyboard teleoperation: an operator flies the robot and the session is recorded as an expert demonstration.

The paper's experts drove the robot "through the same discrete keyboard command interface used by the
autonomous system"; here too the command goes through the same safety layer, the same driver and the same
dwell window as the policy's, and the recording is the same episode format, with the operator's action as
the label (`source` "teleop"). Keys (KEYMAP): w forward, s backward, a left, d right, r up, f down,
space switch (next subgoal); q ends the session, x or Esc is the e-stop.

Keys come from a pluggable source: `TerminalKeys` reads single key presses from a terminal (cbreak mode,
no Enter needed); `ScriptedKeys` replays a list (tests, scripted demos). The frame recorded for a step is
the one captured right after the key press: what the operator was looking at when deciding.
"""
from __future__ import annotations

import os
import select
import sys
import threading
import time
from typing import Protocol

from broncho_jax import actions as A
from broncho_jax.runtime.frames import FrameChecker
from broncho_jax.runtime.loop import RealClock, StatusLine
from broncho_jax.runtime.robots import LinkLost, RobotError
from broncho_jax.runtime.safety import EStop, SafetyLayer, Watchdog

KEYMAP = {"w": A.Action.FORWARD, "s": A.Action.BACKWARD, "a": A.Action.LEFT, "d": A.Action.RIGHT,
          "r": A.Action.UP, "f": A.Action.DOWN, " ": A.Action.SWITCH}
QUIT_KEYS = ("q",)
ESTOP_KEYS = ("x", "\x1b")


class KeySource(Protocol):
  def get(self, timeout_s: float) -> str | None: ...


class ScriptedKeys:
  """Replays keys; when they run out it answers "q" (end of session)."""

  def __init__(self, keys):
    self.keys = list(keys)

  def get(self, timeout_s: float) -> str | None:
    return self.keys.pop(0) if self.keys else "q"


class TerminalKeys:
  """Single key presses from a terminal (POSIX); restores the terminal mode on close."""

  def __init__(self, stream=None):
    import termios
    import tty
    self.stream = stream or sys.stdin
    self.fd = self.stream.fileno()
    if not os.isatty(self.fd):
      raise RuntimeError("keyboard teleoperation needs an interactive terminal on stdin")
    self._saved = termios.tcgetattr(self.fd)
    tty.setcbreak(self.fd)

  def get(self, timeout_s: float) -> str | None:
    ready, _, _ = select.select([self.fd], [], [], max(timeout_s, 0.0))
    return os.read(self.fd, 1).decode(errors="ignore").lower() if ready else None

  def close(self) -> None:
    import termios
    termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)


class KeyEStop:
  """During an autonomous run: a background thread that triggers the e-stop on x or Esc from the terminal."""

  def __init__(self, estop: EStop, keys: KeySource | None = None, poll_s: float = 0.1):
    self.estop, self.poll_s = estop, poll_s
    self.keys = keys if keys is not None else TerminalKeys()
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._run, name="broncho-key-estop", daemon=True)

  def __enter__(self) -> "KeyEStop":
    self._thread.start()
    return self

  def _run(self) -> None:
    while not self._stop.is_set() and not self.estop.triggered:
      key = self.keys.get(self.poll_s)
      if key in ESTOP_KEYS:
        self.estop.trigger("e-stop: key")

  def __exit__(self, *exc) -> None:
    self._stop.set()
    self._thread.join(timeout=1.0)
    if hasattr(self.keys, "close"):
      self.keys.close()


def run_teleop(robot, camera, goals, keys: KeySource, *, recorder=None, safety: SafetyLayer | None = None,
               checker: FrameChecker | None = None, dwell_s: float = 3.0, clock=None, max_steps: int = 2000,
               poll_s: float = 0.2, heartbeat_s: float = 1.0, status: bool = True, status_stream=None) -> dict:
  """Flies on key presses until q, e-stop, the last subgoal's switch, or `max_steps`; returns a summary."""
  clock = clock or RealClock()
  safety = safety or SafetyLayer()
  estop: EStop = safety.estop
  estop.on_trigger(robot.stop)
  checker = checker or FrameChecker()
  line = StatusLine(status_stream, status)
  watchdog = Watchdog(estop, safety.limits.watchdog_s + poll_s).start()
  start, j, held, stop_reason, finished = clock.now(), 0, 0, "", False
  last_beat = time.monotonic()
  try:
    while not estop.triggered and safety.actions < max_steps:
      key = keys.get(poll_s)
      watchdog.kick()        # waiting for a human is not a hang
      if key is None:
        if time.monotonic() - last_beat >= heartbeat_s:
          robot.heartbeat()
          last_beat = time.monotonic()
        continue
      if key in QUIT_KEYS:
        stop_reason = "operator quit"
        break
      if key in ESTOP_KEYS:
        estop.trigger("e-stop: key")
        break
      if key not in KEYMAP:
        continue
      action = KEYMAP[key]
      t_s = clock.now() - start
      frame, stamp = camera.read()
      problem = checker.check(frame, stamp)
      if problem is not None:        # the operator's view is not trustworthy either: no motion
        held += 1
        if recorder is not None:
          recorder.event("hold", reason=problem.reason, detail=problem.detail, time_s=t_s, key=key)
        line.show(f"HOLD {problem}")
        continue
      verdict = safety.begin(action)
      if not verdict.ok:
        if recorder is not None:
          recorder.event("refused", by="safety", action=action, reason=verdict.reason, time_s=t_s)
        line.show(f"REFUSED {action.name.lower()}: {verdict.reason}")
        continue
      sent_at = clock.now()
      try:
        ack = robot.execute(action)
      except (LinkLost, RobotError) as e:
        safety.complete(action, executed=False)
        estop.trigger(f"link lost: {e}" if isinstance(e, LinkLost) else f"robot error: {e}")
        break
      safety.complete(action, ack.report, executed=ack.ok)
      if ack.ok and recorder is not None:
        gen = robot.generation() if hasattr(robot, "generation") else -1
        pose = robot.pose() if hasattr(robot, "pose") else None
        recorder.step(frame, goals[j], action, source="teleop", pose=pose, subgoal_index=j, generation=gen,
                      contact=bool(ack.report.get("contact", False)), time_s=t_s, info=ack.report)
      line.show(f"step {safety.actions:4d} | subgoal {j + 1}/{len(goals)} | {action.name.lower():8s} "
                f"{'ok' if ack.ok else 'REFUSED: ' + ack.detail}")
      if action == A.Action.SWITCH and ack.ok:
        j += 1
        if j >= len(goals):
          finished, stop_reason = True, "finished: switched past the last subgoal"
          break
        continue
      while clock.now() < sent_at + dwell_s and not estop.triggered:   # the same window as the policy's
        clock.sleep(min(sent_at + dwell_s - clock.now(), heartbeat_s))
        robot.heartbeat()
        watchdog.kick()
  except (LinkLost, RobotError) as e:
    estop.trigger(f"link lost: {e}")
  finally:
    watchdog.close()
    line.done()
  stop_reason = stop_reason or estop.reason or f"max_steps ({max_steps}) reached"
  summary = {"reached": bool(getattr(robot, "reached", finished)), "actions": int(safety.actions),
             "episode_dir": None, "finished": finished, "stop_reason": stop_reason, "holds": held,
             "mode": "teleop"}
  if recorder is not None:
    recorder.event("stop", reason=stop_reason)
    summary["episode_dir"] = recorder.close(summary)
  return summary
