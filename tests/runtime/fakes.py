"""Stand-ins for the loop's collaborators, each logging what the loop did to it."""
import time

import numpy as np

from broncho_jax import actions as A
from broncho_jax.runtime.robots import Ack, LinkLost


class ScriptedPolicy:
  """Returns the scripted actions in turn (as one-hot logits) and logs every call."""

  def __init__(self, actions, clock=None):
    self.actions, self.calls, self.clock, self.resets = list(actions), [], clock, 0

  def reset(self):
    self.resets += 1

  def step(self, frame, goal, goal_changed):
    a = self.actions[min(len(self.calls), len(self.actions) - 1)]
    self.calls.append({"frame": np.asarray(frame).copy(), "goal": np.asarray(goal).copy(),
                       "goal_changed": bool(goal_changed), "t": self.clock.now() if self.clock else None})
    logits = np.full(A.NUM_ACTIONS, -1.0, np.float32)
    logits[int(a)] = 1.0
    return logits, np.argsort(-logits, kind="stable")[:5]


class ListCamera:
  """Serves the given frames in order (the last repeats), stamped with increasing timestamps."""

  def __init__(self, frames, clock=None):
    self.frames, self.reads, self.clock, self.read_times = list(frames), 0, clock, []

  def read(self):
    f = self.frames[min(self.reads, len(self.frames) - 1)]
    self.reads += 1
    self.read_times.append(self.clock.now() if self.clock else None)
    return f, time.monotonic()

  def close(self):
    pass


class LogRobot:
  """Executes everything (or raises LinkLost at command `fail_at`); logs commands and stops."""

  def __init__(self, clock=None, fail_at=None, refuse=()):
    self.executed, self.exec_times, self.stops, self.heartbeats = [], [], [], 0
    self.clock, self.fail_at, self.refuse = clock, fail_at, set(refuse)

  def execute(self, action):
    a = A.parse_action(action)
    if self.fail_at is not None and len(self.executed) == self.fail_at:
      raise LinkLost("no ACK within the timeout")
    if a in self.refuse:
      return Ack(a, False, "device refused: LIMIT")
    self.executed.append(a)
    self.exec_times.append(self.clock.now() if self.clock else None)
    return Ack(a, True, "", {}, len(self.executed))

  def stop(self, reason):
    self.stops.append(reason)

  def heartbeat(self):
    self.heartbeats += 1

  def close(self):
    pass
