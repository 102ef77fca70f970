"""Robot drivers: the interface the control loop drives, and the simulated scope.

`execute(action)` blocks until the command is finished (or refused) and returns an `Ack`; it is never
called again before it returned, so commands cannot pile up in a driver. `stop(reason)` is the e-stop
path: it must be safe to call from another thread (signal handler, watchdog) at any moment.
`heartbeat()` is called while the loop waits out the dwell window, so a link that died during the
window is noticed before the next command rather than after it. A dead link raises `LinkLost`; a
command the device refused comes back as `Ack(ok=False)`.

`SimRobot` drives the simulator (`sim.env.BronchoEnv`) through a `SimWorld` it shares with
`cameras.SimCamera`. The serial driver is in `serial_robot.py`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np

from broncho_jax import actions as A


class RobotError(RuntimeError):
  """The robot cannot go on (protocol violation, device fault)."""


class LinkLost(RobotError):
  """No answer from the robot within its timeout, or the port vanished."""


@dataclasses.dataclass
class Ack:
  action: A.Action
  ok: bool                       # False: refused by the device, nothing moved
  detail: str = ""
  report: dict[str, Any] = dataclasses.field(default_factory=dict)   # measured state (bend_deg, moved_mm...)
  seq: int = -1
  duration_s: float = 0.0


class Robot(Protocol):
  def execute(self, action: A.Action) -> Ack: ...

  def stop(self, reason: str) -> None: ...

  def heartbeat(self) -> None: ...

  def close(self) -> None: ...


class SimWorld:
  """One simulated scope in one airway: the state SimRobot moves and SimCamera looks through."""

  def __init__(self, target: str, tree=None, seed: int = 0, start_offset_mm: float = 0.0,
               start_tilt_deg: float = 0.0, env_cfg=None):
    from broncho_jax.sim import airway_gen, env as env_lib   # local: the simulator is only for --robot sim
    self.tree = airway_gen.default_phantom() if tree is None else tree
    self.env = env_lib.BronchoEnv(self.tree, env_cfg or env_lib.EnvConfig())
    self.target = target
    self.obs = self.env.reset(target, seed=seed, start_offset_mm=start_offset_mm, start_tilt_deg=start_tilt_deg)
    self._fresh = True          # the env rendered a frame for the current pose that nobody has read yet
    self._repeat = 0

  @property
  def goals(self) -> np.ndarray:
    """The target plan's virtual subgoal views, uint8 (J, H, W, 3)."""
    return self.env.goals

  def capture(self) -> np.ndarray:
    if self._fresh:
      self._fresh = False
      return self.obs["image"]
    # A second look at an unchanged pose: same view, new sensor noise (a real camera's next frame).
    self._repeat += 1
    return self.env.render_current("real", repeat=self._repeat)

  def stepped(self, obs) -> None:
    self.obs, self._fresh = obs, True

  def pose(self) -> np.ndarray:
    return np.concatenate([self.obs["position"], self.obs["quaternion"]]).astype(np.float32)


class SimRobot:
  """The simulated scope as a robot: the same 2 mm / 9 deg steps, wall contact and bending limits."""

  def __init__(self, world: SimWorld):
    self.world = world
    self.stopped = ""
    self._seq = 0

  def execute(self, action) -> Ack:
    a = A.parse_action(action)
    if self.stopped:
      return Ack(a, False, f"stopped: {self.stopped}")
    env = self.world.env
    if env.done:
      raise RobotError("the simulated episode is over (step budget spent or final subgoal switched)")
    self._seq += 1
    obs, info = env.step(a)
    self.world.stepped(obs)
    report = {"bend_deg": np.asarray(env.state.bend_deg, np.float64).tolist(), "moved_mm": info["moved_mm"],
              "contact": info["contact"], "limited": info["limited"]}
    if info["limited"]:   # the simulated actuator refused the bend at its limit: nothing moved
      return Ack(a, False, "bend refused at the actuator limit", report, self._seq)
    return Ack(a, True, "", report, self._seq)

  def stop(self, reason: str) -> None:
    self.stopped = reason or "stopped"

  def heartbeat(self) -> None:
    pass

  def close(self) -> None:
    pass

  # What only a simulator knows: for the run summary and the recorded episode.
  @property
  def reached(self) -> bool:
    return bool(self.world.env.reached)

  def generation(self) -> int:
    """The generation of the branch holding the tip, on the route or not (the recorded step's field)."""
    return int(self.world.env.generation())

  def route_generation(self) -> int | None:
    """The tip's generation while on the planned route, else None: what the summary's max_generation counts."""
    return self.world.env.route_generation()

  def pose(self) -> np.ndarray:
    return self.world.pose()

  @property
  def contact(self) -> bool:
    return bool(self.world.obs["contact"])
