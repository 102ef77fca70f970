"""The serial driver against a fake device on a pseudo-terminal: ACK/DONE, ERR, timeouts -> link loss, e-stop."""
import os
import select
import threading
import time
import tty

import pytest

from broncho_jax import actions as A
from broncho_jax.runtime.loop import ControlLoop, FakeClock
from broncho_jax.runtime.robots import LinkLost, RobotError
from broncho_jax.runtime.safety import SafetyLayer
from broncho_jax.runtime.serial_robot import SerialRobot, parse_telemetry
from tests.runtime.conftest import varied_frames
from tests.runtime.fakes import ListCamera, ScriptedPolicy


class FakeDevice(threading.Thread):
  """The firmware side of docs/serial_protocol.md on the master end of a pty.

  `script` maps the n-th CMD (0-based) to a behaviour: "ok" (ACK + DONE with telemetry), "err" (ERR LIMIT),
  "silent" (no answer), "ack_only" (ACK, never DONE), "wrong_seq" (ACK with another number), "fault"
  (unsolicited FAULT), "nan" (ACK, moves, DONE with bend_h=nan bend_v=nan), "ack_err" (ACK, moves, then ERR
  without telemetry), "ack_err_state" (ACK, moves, then ERR with its state). Every received line is kept in
  `received`; `bend` is where the device really is.
  """

  def __init__(self, script=(), hello="HELLO broncho-serial 1 fake-arm", pong=True):
    super().__init__(daemon=True)
    self.master, slave = os.openpty()
    tty.setraw(slave)
    self.port = os.ttyname(slave)
    self._slave = slave
    self.script, self.hello, self.pong = list(script), hello, pong
    self.received, self.commands, self._halt = [], 0, threading.Event()   # not `_stop`: Thread.join calls its own
    self.bend = [0.0, 0.0]
    self.start()

  def _send(self, line):
    os.write(self.master, (line + "\n").encode())

  def run(self):
    buf = b""
    while not self._halt.is_set():
      # Polls, so close() can join the thread before freeing its fd numbers: a thread still blocked in
      # read() on a closed master's number would read the next test's pty (openpty reuses the numbers) and
      # answer that test's commands with this device's script (a flake seen once in CI).
      if not select.select([self.master], [], [], 0.05)[0]:
        continue
      try:
        chunk = os.read(self.master, 256)
      except OSError:
        return
      buf += chunk
      while b"\n" in buf:
        raw, buf = buf.split(b"\n", 1)
        self._answer(raw.decode().strip())

  def _answer(self, line):
    self.received.append(line)
    tok = line.split()
    if tok[0] == "HELLO" and self.hello:
      self._send(self.hello)
    elif tok[0] == "PING" and self.pong:
      self._send(f"PONG {tok[1]}")
    elif tok[0] == "STOP":
      self._send("STOPPED")
    elif tok[0] == "CMD":
      seq, behaviour = tok[1], (self.script[self.commands] if self.commands < len(self.script) else "ok")
      self.commands += 1
      if behaviour in ("ok", "nan", "ack_err", "ack_err_state"):
        self._send("# moving")                      # log lines are ignored by the host
        self._send(f"ACK {seq}")
        if tok[2] in ("LEFT", "RIGHT"):
          self.bend[0] += 9.0 if tok[2] == "RIGHT" else -9.0
        if behaviour == "ok":
          self._send(f"DONE {seq} bend_h={self.bend[0]} bend_v={self.bend[1]} insertion=2.0")
        elif behaviour == "nan":
          self._send(f"DONE {seq} bend_h=nan bend_v=nan")
        elif behaviour == "ack_err":
          self._send(f"ERR {seq} STALL servo 2")
        else:
          self._send(f"ERR {seq} STALL servo 2 bend_h={self.bend[0]} bend_v={self.bend[1]}")
      elif behaviour == "err":
        self._send(f"ERR {seq} LIMIT bending range")
      elif behaviour == "ack_only":
        self._send(f"ACK {seq}")
      elif behaviour == "wrong_seq":
        self._send(f"ACK {int(seq) + 7}")
      elif behaviour == "fault":
        self._send("FAULT motor overcurrent")

  def close(self):
    self._halt.set()
    self.join(timeout=2.0)
    for fd in (self.master, self._slave):
      try:
        os.close(fd)
      except OSError:
        pass


@pytest.fixture
def device(request):
  dev = FakeDevice(**getattr(request, "param", {}))
  yield dev
  dev.close()


def _robot(dev, **kw):
  return SerialRobot(dev.port, ack_timeout_s=kw.pop("ack", 0.3), motion_timeout_s=kw.pop("motion", 0.5), **kw)


def test_command_ack_done_with_telemetry(device):
  robot = _robot(device)
  assert robot.device == "fake-arm"
  ack = robot.execute(A.Action.RIGHT)
  assert ack.ok and ack.seq == 1 and ack.report == {"bend_deg": [9.0, 0.0], "insertion_mm": 2.0}
  assert robot.execute(A.Action.SWITCH).ok                     # switch never reaches the wire
  robot.heartbeat()
  assert device.received == ["HELLO", "CMD 1 RIGHT", "PING 1"]
  robot.close()


@pytest.mark.parametrize("device", [{"script": ["err", "ok"]}], indirect=True)
def test_a_refusal_is_reported_and_the_link_stays_up(device):
  robot = _robot(device)
  ack = robot.execute(A.Action.LEFT)
  assert not ack.ok and "LIMIT bending range" in ack.detail
  assert robot.execute(A.Action.LEFT).ok
  robot.close()


@pytest.mark.parametrize("device,behaviour,timeout", [({"script": ["silent"]}, "silent", 0.3),
                                                      ({"script": ["ack_only"]}, "ack_only", 0.5)],
                         indirect=["device"])
def test_a_missing_answer_is_link_loss_and_sends_stop(device, behaviour, timeout):
  robot = _robot(device)
  t0 = time.monotonic()
  with pytest.raises(LinkLost, match="DONE 1" if behaviour == "ack_only" else "ACK 1"):
    robot.execute(A.Action.FORWARD)
  assert timeout <= time.monotonic() - t0 < timeout + 0.5
  time.sleep(0.05)
  assert device.received[-1] == "STOP"
  assert not robot.execute(A.Action.FORWARD).ok             # latched: nothing more goes out
  assert device.received.count("CMD 1 FORWARD") == 1 and not any(r.startswith("CMD 2") for r in device.received)


@pytest.mark.parametrize("device", [{"script": ["wrong_seq"]}, {"script": ["fault"]}], indirect=True)
def test_wrong_sequence_numbers_and_faults_stop_the_robot(device):
  robot = _robot(device)
  with pytest.raises(RobotError):
    robot.execute(A.Action.UP)
  assert robot.stopped


@pytest.mark.parametrize("device", [{"pong": False}], indirect=True)
def test_heartbeat_timeout_is_link_loss(device):
  robot = _robot(device)
  with pytest.raises(LinkLost, match="PONG 1"):
    robot.heartbeat()


@pytest.mark.parametrize("device", [{"hello": "HELLO other-protocol 3"}, {"hello": ""}], indirect=True)
def test_handshake_refuses_a_foreign_or_silent_device(device):
  with pytest.raises(RobotError):
    _robot(device)


@pytest.mark.parametrize("device", [{"script": ["ok", "ok", "silent"]}], indirect=True)
def test_loop_over_serial_stops_and_reports_on_link_loss(device):
  clock = FakeClock()
  robot = _robot(device)
  loop = ControlLoop(ScriptedPolicy([A.Action.FORWARD]), robot, ListCamera(varied_frames(10, 2), clock),
                     varied_frames(2, 3), clock=clock, dwell_s=0.0, status=False)
  summary = loop.run()
  assert summary["actions"] == 2 and summary["stop_reason"].startswith("link lost")
  time.sleep(0.05)
  assert "STOP" in device.received and sum(r.startswith("CMD") for r in device.received) == 3


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf", "1e999"])
def test_non_finite_telemetry_is_refused(value):
  with pytest.raises(RobotError, match=rf"bend_h={value}.* not a finite number"):
    parse_telemetry([f"bend_h={value}", "bend_v=0.0"])
  assert parse_telemetry(["bend_h=-9.0", "bend_v=0", "contact=1"]) == {"bend_deg": [-9.0, 0.0], "contact": True}


@pytest.mark.parametrize("device", [{"script": ["nan"] * 40}], indirect=True)
def test_nan_telemetry_stops_the_run_instead_of_switching_the_limits_off(device):
  """Every comparison with NaN is false: a NaN articulation adopted by the safety layer would let every bend
  through (40 of 40 LEFT accepted, the device at -360 deg, limit -210)."""
  clock = FakeClock()
  loop = ControlLoop(ScriptedPolicy([A.Action.LEFT]), _robot(device), ListCamera(varied_frames(45, 2), clock),
                     varied_frames(2, 3), clock=clock, dwell_s=0.0, max_refusals=50, status=False)
  summary = loop.run()
  time.sleep(0.05)
  assert sum(r.startswith("CMD") for r in device.received) == 1 and device.bend[0] == -9.0
  assert "STOP" in device.received and "not a finite number" in summary["stop_reason"]


@pytest.mark.parametrize("device", [{"script": ["ack_err"]}], indirect=True)
def test_err_after_ack_without_the_state_stops_the_robot(device):
  """The device acknowledged, so it may have moved before it failed: without its reported state the host's
  articulation would drift from the device's."""
  robot = _robot(device)
  with pytest.raises(RobotError, match="ERR after ACK"):
    robot.execute(A.Action.LEFT)
  time.sleep(0.05)
  assert robot.stopped and device.received[-1] == "STOP"
  assert not robot.execute(A.Action.LEFT).ok and device.received.count("STOP") == 1


@pytest.mark.parametrize("device", [{"script": ["ack_err_state", "err"]}], indirect=True)
def test_err_after_ack_carries_the_state_and_err_before_ack_does_not(device):
  robot = _robot(device)
  ack = robot.execute(A.Action.LEFT)
  assert not ack.ok and "STALL servo 2" in ack.detail and ack.report == {"bend_deg": [-9.0, 0.0]}
  ack = robot.execute(A.Action.LEFT)           # refused before any motion: nothing to report
  assert not ack.ok and ack.report == {} and not robot.stopped


@pytest.mark.parametrize("device", [{"script": ["ack_err_state"] * 40}], indirect=True)
def test_motion_before_an_err_is_counted_and_the_limits_hold(device):
  """ACK, motion, ERR: the loop must adopt where the device is (it was -405 deg while the host believed it
  was inside the limits)."""
  clock = FakeClock()
  safety = SafetyLayer()
  loop = ControlLoop(ScriptedPolicy([A.Action.LEFT]), _robot(device), ListCamera(varied_frames(45, 2), clock),
                     varied_frames(2, 3), clock=clock, dwell_s=0.0, max_refusals=30, safety=safety, status=False)
  summary = loop.run()
  assert device.bend[0] == -207.0 and safety.bend_deg[0] == -207.0     # 23 bends; the 24th refused by the host
  assert sum(r.startswith("CMD") for r in device.received) == 23 and summary["stop_reason"].startswith("safety")


@pytest.mark.parametrize("device", [{"script": ["ack_err"] * 40}], indirect=True)
def test_loop_stops_on_an_err_after_ack_without_the_state(device):
  clock = FakeClock()
  loop = ControlLoop(ScriptedPolicy([A.Action.LEFT]), _robot(device), ListCamera(varied_frames(45, 2), clock),
                     varied_frames(2, 3), clock=clock, dwell_s=0.0, max_refusals=30, status=False)
  summary = loop.run()
  time.sleep(0.05)
  assert sum(r.startswith("CMD") for r in device.received) == 1 and "STOP" in device.received
  assert summary["stop_reason"].startswith("robot error") and "ERR after ACK" in summary["stop_reason"]
