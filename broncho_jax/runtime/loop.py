"""The control loop of the paper: capture -> check -> infer -> decide -> safety -> execute -> dwell -> record.

One cycle per command, synchronous with the actuation (paper, Supplementary Text: "Action Space and
Safety-Critical Control Strategy"): after a motion the loop waits out a fixed window (3.0 s by default,
measured from the moment the command was sent) and takes no new frame and runs no inference inside it, so
commands can never accumulate and every frame shows a scope at rest. A switch (action 6) moves nothing,
so it advances the subgoal without a window; switching past the last subgoal ends the run.

Decisions: the reactive policy's argmax (source "reactive"), unless a `strategic` object is given
(`broncho_jax.agents.strategic.StrategicAgent`, or anything with the same method): its
`step(ctx) -> Decision(action | None, source, info)` sees a `DecisionContext` (frame, goal, logits, top-k,
recent frames, the route's arrow view and generations) and its decision is executed as returned; `action`
None is the paper's "no action": nothing moves this cycle (a rejected preop prior, an LLM query running)
and the loop looks again after `strategic_hold_s`. Whatever decides, the safety layer has the last word,
and a frame that fails the checks is held (no inference, no motion) and logged.
An exception inside the loop (a camera that raises, a plug-in that returns no Decision or no action, a driver
error) triggers the e-stop (STOP sent, latched) and ends the run as aborted: the summary's `aborted` is true,
`stop_reason` is "error: <type>: <message>", and the recording is closed as aborted.

Timing: `clock.now()/sleep()` pace the loop (a `FakeClock` runs simulated time without sleeping);
latencies are measured with `time.perf_counter` whatever the clock.
"""
from __future__ import annotations

import collections
import dataclasses
import sys
import time
import traceback
from typing import Any

import numpy as np

from broncho_jax import actions as A
from broncho_jax.runtime.frames import FrameChecker
from broncho_jax.runtime.robots import LinkLost, RobotError
from broncho_jax.runtime.safety import EStop, SafetyLayer, Watchdog


class RealClock:
  def now(self) -> float:
    return time.monotonic()

  def sleep(self, seconds: float) -> None:
    if seconds > 0:
      time.sleep(seconds)


class FakeClock:
  """Simulated time: `sleep` advances it instantly (dwell windows cost nothing in simulation runs)."""

  def __init__(self, start: float = 0.0):
    self.t = float(start)

  def now(self) -> float:
    return self.t

  def sleep(self, seconds: float) -> None:
    self.t += max(float(seconds), 0.0)


@dataclasses.dataclass
class Decision:
  action: Any                     # an action (int, name or Action), or None: let the reactive agent act
  source: str = "strategic"
  info: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class DecisionContext:
  """What the strategic agent sees each cycle (agents/strategic.py CycleContext.coerce reads these names)."""
  step: int
  frame: np.ndarray                    # the live frame (H, W, 3) uint8
  goal: np.ndarray                     # the active virtual subgoal view
  subgoal_index: int
  num_subgoals: int
  logits: np.ndarray                   # (7,) reactive logits
  topk: np.ndarray                     # reactive top-k actions, best first
  reactive_action: int
  time_s: float
  target: str = ""
  history_frames: np.ndarray | None = None   # (n, H, W, 3) the last good frames, oldest first, current last
  arrow_view: np.ndarray | None = None       # the subgoal view with the planned direction drawn (LLM prompt)
  subgoal_generation: int = 0
  terminal_generation: int = 0


def percentile_ms(values: list[float], q: float) -> float | None:
  return round(float(np.percentile(values, q)) * 1e3, 3) if values else None


class StatusLine:
  """One carriage-return-updated line on stderr (nothing when disabled or not wanted)."""

  def __init__(self, stream=None, enabled: bool = True):
    self.stream, self.enabled, self._width = stream or sys.stderr, enabled, 0

  def show(self, text: str) -> None:
    if self.enabled:
      self.stream.write("\r" + text.ljust(self._width))
      self.stream.flush()
      self._width = len(text)

  def done(self) -> None:
    if self.enabled and self._width:
      self.stream.write("\n")
      self.stream.flush()


class ControlLoop:
  def __init__(self, bundle, robot, camera, goals, *, strategic=None, dwell_s: float = 3.0, clock=None,
               safety: SafetyLayer | None = None, checker: FrameChecker | None = None, recorder=None,
               estop: EStop | None = None, max_steps: int = 600, max_holds: int = 20, max_refusals: int = 5,
               hold_retry_s: float = 0.05, heartbeat_s: float = 1.0, watchdog_s: float | None = None,
               strategic_hold_s: float = 0.5, max_strategic_hold_s: float = 300.0, target: str = "",
               arrow_views=None, subgoal_generations=None, terminal_generation: int = 0, history_len: int = 4,
               status: bool = True, status_stream=None):
    self.policy = bundle.policy if hasattr(bundle, "policy") else bundle
    self.robot, self.camera, self.strategic = robot, camera, strategic
    self.goals = np.asarray(goals)
    if self.goals.ndim != 4 or len(self.goals) == 0:
      raise ValueError(f"goals must be (J, H, W, 3) subgoal views with J >= 1, got shape {self.goals.shape}")
    self.dwell_s, self.clock = float(dwell_s), clock or RealClock()
    if self.dwell_s < 0:
      raise ValueError(f"dwell must be >= 0 s, got {dwell_s}")
    self.estop = estop or (safety.estop if safety is not None else EStop())
    self.safety = safety or SafetyLayer(estop=self.estop)
    self.checker = checker or FrameChecker()
    self.recorder = recorder
    self.max_steps, self.max_holds, self.max_refusals = int(max_steps), int(max_holds), int(max_refusals)
    self.hold_retry_s, self.heartbeat_s = hold_retry_s, heartbeat_s
    self.watchdog_s = watchdog_s if watchdog_s is not None else self.safety.limits.watchdog_s
    self.strategic_hold_s, self.max_strategic_hold_s = float(strategic_hold_s), float(max_strategic_hold_s)
    self.target, self.arrow_views, self.terminal_generation = target, arrow_views, int(terminal_generation)
    self.subgoal_generations = None if subgoal_generations is None else [int(g) for g in subgoal_generations]
    self.history: collections.deque = collections.deque(maxlen=max(int(history_len), 1))
    self.status = StatusLine(status_stream, status)
    self.estop.on_trigger(lambda reason: self.robot.stop(reason))

  # ------------------------------------------------------------------------------------------ helpers
  def _generation(self) -> int:
    gen = getattr(self.robot, "generation", None)
    return int(gen()) if callable(gen) else -1

  def _max_generation(self, best: int | None) -> int:
    """The summary's max_generation after this cycle: the deepest generation *on the planned route* (a
    simulated robot's `route_generation`, sim.planner.route_generation -- the eval harness's definition); a flight
    starts at 0 (the trachea); -1 throughout for a robot that cannot tell (a real one)."""
    gen = getattr(self.robot, "route_generation", None)
    if not callable(gen):
      return -1
    g = gen()
    return max(0 if best is None else best, -1 if g is None else int(g))

  def _dwell(self, until: float, watchdog: Watchdog) -> None:
    """Wait out the window; heartbeats keep the link checked (and the watchdog fed) while nothing moves."""
    while not self.estop.triggered:
      left = until - self.clock.now()
      if left <= 0:
        return
      self.clock.sleep(min(left, self.heartbeat_s))
      self.robot.heartbeat()
      watchdog.kick()

  def _undo(self, undo) -> int:
    state, encoded_goal = undo
    if state is not None:
      self.policy.state = state
    return encoded_goal

  def _dwell_or_stop(self, sent_at: float, watchdog: Watchdog) -> bool:
    """The window after a command; False when the link died in it (the e-stop is then triggered)."""
    try:
      self._dwell(sent_at + self.dwell_s, watchdog)
    except (LinkLost, RobotError) as e:
      self.estop.trigger(f"link lost: {e}" if isinstance(e, LinkLost) else f"robot error: {e}")
      return False
    return not self.estop.triggered

  def _decide(self, step: int, frame, goal, j: int, logits, topk, t_s: float):
    """(action or None, source, info): None only from a strategic agent's "no action"."""
    reactive = int(topk[0])
    if self.strategic is None:
      return A.Action(reactive), "reactive", {}
    ctx = DecisionContext(step, frame, goal, j, len(self.goals), logits, topk, reactive, t_s, target=self.target,
                          history_frames=np.stack(self.history),
                          arrow_view=None if self.arrow_views is None else self.arrow_views[j],
                          subgoal_generation=self.subgoal_generations[j] if self.subgoal_generations else 0,
                          terminal_generation=self.terminal_generation)
    d = self.strategic.step(ctx)
    if not hasattr(d, "action"):   # read as "no action", a plug-in bug would hold the run silently for minutes
      raise TypeError(f"strategic agent {type(self.strategic).__name__}.step returned {d!r}, not a Decision "
                      f"(action | None, source, info)")
    info = dict(getattr(d, "info", {}) or {})
    source = str(getattr(d, "source", "strategic"))
    action = getattr(d, "action", None)
    return (None if action is None else A.parse_action(action)), source, info

  # ---------------------------------------------------------------------------------------------- run
  def run(self) -> dict:
    self.policy.reset()
    self.checker.reset()
    self.safety.reset_episode()
    start, wall_start = self.clock.now(), time.perf_counter()
    if hasattr(self.strategic, "reset"):
      self.strategic.reset()
    self.history.clear()
    j, encoded_goal, held_since = 0, -1, None
    cycles = holds = refusals = consecutive_holds = consecutive_refusals = strategic_holds = 0
    max_gen, finished, stop_reason = self._max_generation(None), False, ""
    sources: dict[str, int] = {}
    infer_s, cycle_s = [], []
    llm_wait_s = 0.0
    watchdog = Watchdog(self.estop, self.watchdog_s).start()
    aborted = False
    try:
      while True:
        if self.estop.triggered:
          stop_reason = self.estop.reason
          break
        if self.safety.actions >= self.max_steps:
          stop_reason = f"max_steps ({self.max_steps}) reached"
          break
        # Holds and refusals alternating forever; the strategic agent's deliberate waits have their own limit.
        if cycles - strategic_holds >= 3 * self.max_steps + self.max_holds:
          stop_reason = f"{cycles} cycles without finishing ({holds} holds, {refusals} refusals)"
          break
        cycles += 1
        t0 = time.perf_counter()
        t_s = self.clock.now() - start
        frame, stamp = self.camera.read()
        t1 = time.perf_counter()
        problem = self.checker.check(frame, stamp)
        if problem is not None:
          holds, consecutive_holds = holds + 1, consecutive_holds + 1
          self._log("hold", reason=problem.reason, detail=problem.detail, time_s=t_s, subgoal_index=j)
          self.status.show(f"HOLD {problem} ({consecutive_holds} in a row)")
          if consecutive_holds >= self.max_holds:
            stop_reason = f"camera: {consecutive_holds} consecutive bad frames (last: {problem})"
            break
          self.clock.sleep(self.hold_retry_s)
          watchdog.kick()
          continue
        consecutive_holds = 0
        self.history.append(frame)
        goal = self.goals[j]
        # The stream state must advance only with executed steps (its history is "the frame one action ago",
        # as in training): a cycle that moves nothing puts the state back.
        undo = (getattr(self.policy, "state", None), encoded_goal)
        logits, topk = self.policy.step(frame, goal, j != encoded_goal)
        encoded_goal = j
        t2 = time.perf_counter()
        action, source, info = self._decide(cycles, frame, goal, j, logits, topk, t_s)
        t3 = time.perf_counter()
        # The robot holds while an LLM answer is awaited; the strategic agent reports each answer's latency (the
        # eval harness sums the same field, eval/hierarchy.py).
        llm_wait_s += float(info.get("llm_latency_s") or 0.0)
        if action is None:     # the strategic agent's "no action": nothing moves, look again shortly
          encoded_goal = self._undo(undo)
          held_since = t_s if held_since is None else held_since
          strategic_holds += 1
          self._log("no_action", source=source, info=info, time_s=t_s, subgoal_index=j)
          self.status.show(f"no action ({source}) for {t_s - held_since:.1f} s")
          if t_s - held_since > self.max_strategic_hold_s:
            stop_reason = f"strategic agent held for more than {self.max_strategic_hold_s:g} s ({source})"
            break
          self.clock.sleep(self.strategic_hold_s)
          watchdog.kick()
          continue
        held_since = None
        verdict = self.safety.begin(action)
        if not verdict.ok:
          encoded_goal = self._undo(undo)
          refusals, consecutive_refusals = refusals + 1, consecutive_refusals + 1
          self._log("refused", by="safety", action=action, reason=verdict.reason, source=source, time_s=t_s)
          self.status.show(f"REFUSED {action.name.lower()}: {verdict.reason}")
          if self.estop.triggered or consecutive_refusals >= self.max_refusals:
            stop_reason = self.estop.reason or f"safety: {consecutive_refusals} refusals in a row ({verdict.reason})"
            break
          self.clock.sleep(self.hold_retry_s)
          continue
        sent_at = self.clock.now()
        try:
          ack = self.robot.execute(action)
        except (LinkLost, RobotError) as e:
          self.safety.complete(action, executed=False)
          stop_reason = f"{'link lost' if isinstance(e, LinkLost) else 'robot error'}: {e}"
          self.estop.trigger(stop_reason)
          break
        self.safety.complete(action, ack.report, executed=ack.ok)
        t4 = time.perf_counter()
        if not ack.ok:
          encoded_goal = self._undo(undo)
          refusals, consecutive_refusals = refusals + 1, consecutive_refusals + 1
          self._log("refused", by="robot", action=action, reason=ack.detail, source=source, time_s=t_s)
          if consecutive_refusals >= self.max_refusals:
            stop_reason = f"robot: {consecutive_refusals} refusals in a row ({ack.detail})"
            break
          # A device may refuse after it started moving (ERR after ACK): the window applies all the same.
          if action != A.Action.SWITCH and not self._dwell_or_stop(sent_at, watchdog):
            stop_reason = self.estop.reason
            break
          continue
        consecutive_refusals = 0
        sources[source] = sources.get(source, 0) + 1
        gen = self._generation()
        max_gen = self._max_generation(max_gen)
        timings = {"capture": (t1 - t0) * 1e3, "infer": (t2 - t1) * 1e3, "decide": (t3 - t2) * 1e3,
                   "execute": (t4 - t3) * 1e3}
        infer_s.append(t2 - t1)
        cycle_s.append(t4 - t0)
        if self.recorder is not None:
          pose = self.robot.pose() if hasattr(self.robot, "pose") else None
          self.recorder.step(frame, goal, action, source=source, pose=pose, subgoal_index=j, generation=gen,
                             contact=bool(ack.report.get("contact", False)), time_s=t_s, timings_ms=timings,
                             logits=logits, topk=topk, info={**info, **ack.report, "seq": ack.seq})
        self.status.show(f"step {self.safety.actions:4d} | subgoal {j + 1}/{len(self.goals)} | gen {gen:2d} | "
                         f"{action.name.lower():8s} ({source}) | infer {(t2 - t1) * 1e3:6.1f} ms | "
                         f"holds {holds}")
        watchdog.kick()
        if action == A.Action.SWITCH:
          j += 1
          if j >= len(self.goals):
            finished, stop_reason = True, "finished: switched past the last subgoal"
            break
          continue
        if not self._dwell_or_stop(sent_at, watchdog):
          stop_reason = self.estop.reason
          break
    except Exception as e:  # noqa: BLE001 -- whatever failed (camera, plug-in, driver), the robot must stop
      # Left to propagate, nothing would send STOP (the device would be left to its own watchdog, unlatched)
      # and the recording would stay open: stop and latch first, then end the run as aborted with the reason.
      aborted, stop_reason = True, f"error: {type(e).__name__}: {e}"
      self.estop.trigger(stop_reason)
      if self.safety.in_flight is not None:    # the driver raised mid-command; the latched e-stop covers it
        self.safety.complete(self.safety.in_flight, executed=False)
      try:
        self._log("aborted", reason=stop_reason, traceback=traceback.format_exc())
      except Exception:  # noqa: BLE001 -- the recorder may be what failed; the summary still reports it
        pass
    except BaseException as e:   # KeyboardInterrupt, SystemExit: not ours to swallow, but the robot stops first
      self.estop.trigger(f"aborted: {type(e).__name__}")
      raise
    finally:
      watchdog.close()
      self.status.done()
    reached = bool(getattr(self.robot, "reached", finished))
    summary = {"reached": reached, "actions": int(self.safety.actions), "max_generation": int(max_gen),
               "episode_dir": None, "finished": finished, "stop_reason": stop_reason, "cycles": cycles,
               "subgoal_index": min(j, len(self.goals) - 1), "num_subgoals": len(self.goals), "holds": holds,
               "refusals": refusals, "no_action_cycles": strategic_holds, "sources": sources, "aborted": aborted,
               "duration_s": round(self.clock.now() - start, 3),       # on the loop's clock (simulated or real)
               "wall_s": round(time.perf_counter() - wall_start, 3),
               # The LLM answers' latencies: a simulated provider's are simulated, not slept (not in duration_s)
               "llm_wait_s": round(llm_wait_s, 3),
               "latency_ms": {"infer_p50": percentile_ms(infer_s, 50), "infer_p95": percentile_ms(infer_s, 95),
                              "cycle_p50": percentile_ms(cycle_s, 50), "cycle_p95": percentile_ms(cycle_s, 95)}}
    if self.recorder is not None:
      self._log("stop", reason=stop_reason)
      summary["episode_dir"] = self.recorder.close(summary, aborted=stop_reason if aborted else None)
    return summary

  def _log(self, kind: str, **fields) -> None:
    if self.recorder is not None:
      self.recorder.event(kind, **fields)
