"""The serial robot driver: the line protocol of docs/serial_protocol.md over pyserial.

Host and device exchange ASCII lines ending in "\\n". One command is in flight at a time:
  host  CMD <seq> <ACTION>        device  ACK <seq>            (accepted, motion starting)
                                  device  DONE <seq> [k=v ...] (motion finished; optional telemetry)
                               or device  ERR <seq> <reason>   (refused or failed; nothing (more) moves)
                                  (an ERR after ACK must carry the state the motion changed, bend_h= bend_v=
                                  or insertion=/moved=: the host adopts it; without it the host stops)
  host  PING <n>                  device  PONG <n>             (heartbeat, during the dwell window)
  host  STOP                      device  STOPPED              (e-stop: motors halt, device latches)
  host  HELLO                     device  HELLO broncho-serial <version>
Unsolicited device lines: "FAULT <reason>" (stops the run), "# ..." (log, ignored).
No ACK within `ack_timeout_s`, no DONE within `motion_timeout_s`, no PONG within `ack_timeout_s`, or a
dead port is link loss: the driver sends STOP (best effort) and raises `LinkLost`. An answer with the wrong
sequence number is a protocol error (`RobotError`): host and device disagree about what is moving.
SWITCH is not a motion: it never goes to the device.
"""
from __future__ import annotations

import math
import threading
import time

from broncho_jax import actions as A
from broncho_jax.runtime.robots import Ack, LinkLost, RobotError

PROTOCOL = "broncho-serial"
PROTOCOL_VERSION = 1
WIRE_NAMES = {a: a.name for a in A.MOTION_ACTIONS}     # FORWARD BACKWARD LEFT RIGHT UP DOWN


def parse_telemetry(tokens: list[str]) -> dict:
  """DONE's optional `bend_h=.. bend_v=.. insertion=.. moved=.. contact=0|1` tokens as a safety report.

  Non-finite values (nan, inf, an overflowing 1e999) are refused: NaN compares false with every limit, so a
  safety layer that adopted it would let every later command through."""
  values = {}
  for tok in tokens:
    key, sep, val = tok.partition("=")
    if not sep:
      continue
    try:
      values[key] = float(val)
    except ValueError:
      raise RobotError(f"telemetry {tok!r} is not key=number") from None
    if not math.isfinite(values[key]):
      raise RobotError(f"telemetry {tok!r} is not a finite number: the device's state is unknown")
  report = {}
  if "bend_h" in values and "bend_v" in values:
    report["bend_deg"] = [values["bend_h"], values["bend_v"]]
  if "insertion" in values:
    report["insertion_mm"] = values["insertion"]
  if "moved" in values:
    report["moved_mm"] = values["moved"]
  if "contact" in values:
    report["contact"] = values["contact"] != 0
  return report


class SerialRobot:
  def __init__(self, port: str, baudrate: int = 115200, ack_timeout_s: float = 0.5,
               motion_timeout_s: float = 5.0, handshake: bool = True, connection=None):
    """`connection`: an already open serial-like object (tests); otherwise `serial.Serial(port, ...)`."""
    if connection is None:
      import serial  # pyserial: a runtime dependency, imported only when a serial robot is used
      connection = serial.Serial(port, baudrate=baudrate, timeout=ack_timeout_s, write_timeout=ack_timeout_s)
    self.conn, self.port = connection, port
    self.ack_timeout_s, self.motion_timeout_s = float(ack_timeout_s), float(motion_timeout_s)
    self._seq, self._ping = 0, 0
    self._buf = b""
    self._lock = threading.Lock()   # execute/heartbeat vs each other; stop() deliberately bypasses it
    self.stopped = ""
    self.device = ""
    if handshake:
      self._hello()

  # ---- wire -----------------------------------------------------------------------------------------
  def _write(self, line: str) -> None:
    try:
      self.conn.write((line + "\n").encode("ascii"))
      self.conn.flush()
    except Exception as e:  # noqa: BLE001 -- any write failure on the port is a lost link
      raise LinkLost(f"{self.port}: write failed ({type(e).__name__}: {e})") from None

  def _read_line(self, deadline: float, waiting_for: str) -> str:
    while b"\n" not in self._buf:
      left = deadline - time.monotonic()
      if left <= 0:
        raise LinkLost(f"{self.port}: no {waiting_for} within the timeout")
      try:
        self.conn.timeout = min(left, 0.1)
        chunk = self.conn.read(max(1, getattr(self.conn, "in_waiting", 0) or 1))
      except Exception as e:  # noqa: BLE001 -- the port vanished (USB unplugged, device reset)
        raise LinkLost(f"{self.port}: read failed ({type(e).__name__}: {e})") from None
      self._buf += chunk
    raw, self._buf = self._buf.split(b"\n", 1)
    return raw.decode("ascii", errors="replace").strip()

  def _expect(self, deadline: float, waiting_for: str) -> list[str]:
    """The next meaningful line as tokens; log lines skipped, FAULT raised."""
    while True:
      line = self._read_line(deadline, waiting_for)
      if not line or line.startswith("#"):
        continue
      tokens = line.split()
      if tokens[0] == "STOPPED":      # the answer to an earlier STOP, which is sent without reading
        self.stopped = self.stopped or "device stopped"
        continue
      if tokens[0] == "FAULT":
        self.stopped = "device fault: " + " ".join(tokens[1:])
        raise RobotError(f"{self.port}: device FAULT {' '.join(tokens[1:])}")
      return tokens

  def _hello(self) -> None:
    with self._lock:
      self._write("HELLO")
      tokens = self._expect(time.monotonic() + self.ack_timeout_s, "HELLO reply")
    if tokens[:2] != ["HELLO", PROTOCOL] or len(tokens) < 3 or tokens[2] != str(PROTOCOL_VERSION):
      raise RobotError(f"{self.port}: device answered {' '.join(tokens)!r}, expected "
                       f"'HELLO {PROTOCOL} {PROTOCOL_VERSION}'")
    self.device = " ".join(tokens[3:])

  # ---- Robot interface --------------------------------------------------------------------------------
  def execute(self, action) -> Ack:
    a = A.parse_action(action)
    if a == A.Action.SWITCH:
      return Ack(a, True, "switch: no motion")
    if self.stopped:
      return Ack(a, False, f"stopped: {self.stopped}")
    with self._lock:
      self._seq += 1
      seq, t0 = self._seq, time.monotonic()
      self._write(f"CMD {seq} {WIRE_NAMES[a]}")
      try:
        tokens = self._expect(t0 + self.ack_timeout_s, f"ACK {seq}")
        if tokens[0] == "ERR":
          return self._refused(a, seq, tokens, t0)
        self._check(tokens, "ACK", seq)
        tokens = self._expect(t0 + self.motion_timeout_s, f"DONE {seq}")
        if tokens[0] == "ERR":
          return self._refused(a, seq, tokens, t0, after_ack=True)
        self._check(tokens, "DONE", seq)
        report = self._telemetry(tokens[2:])
      except LinkLost:
        self.stop(f"link lost during {WIRE_NAMES[a]} (seq {seq})")
        raise
      return Ack(a, True, "", report, seq, time.monotonic() - t0)

  def _telemetry(self, tokens: list[str]) -> dict:
    try:
      return parse_telemetry(tokens)
    except RobotError as e:   # the motion happened but where the device is now is unknown: stop it
      self.stop(f"bad telemetry: {e}")
      raise RobotError(f"{self.port}: {e}") from None

  def _check(self, tokens: list[str], kind: str, seq: int) -> None:
    if tokens[0] != kind or len(tokens) < 2 or tokens[1] != str(seq):
      self.stop(f"protocol error: expected {kind} {seq}, got {' '.join(tokens)!r}")
      raise RobotError(f"{self.port}: expected '{kind} {seq}', got {' '.join(tokens)!r}")

  def _refused(self, a, seq: int, tokens: list[str], t0: float, after_ack: bool = False) -> Ack:
    if len(tokens) < 2 or tokens[1] != str(seq):
      self._check(tokens, "ERR", seq)
    reason = " ".join(tokens[2:]) or "unspecified"
    if reason.split()[0] == "STOPPED":
      self.stopped = "device is stopped"
    report = {}
    if after_ack:
      # ACKed: the motion started, so part of it may have happened. Without the device's state the host's
      # articulation would drift from the device's (the safety layer never counts a refused command).
      report = self._telemetry(tokens[2:])
      needed = ("bend_deg",) if a in A.BEND_ACTIONS else ("insertion_mm", "moved_mm")
      if not any(k in report for k in needed):
        what = "bend_h= bend_v=" if a in A.BEND_ACTIONS else "insertion= or moved="
        self.stop(f"ERR after ACK without the device's state ({WIRE_NAMES[a]}, seq {seq})")
        raise RobotError(f"{self.port}: ERR after ACK for {WIRE_NAMES[a]} (seq {seq}: {reason}) without {what}: "
                         f"the device may have moved and its state is unknown")
    return Ack(a, False, f"device refused: {reason}", report, seq, time.monotonic() - t0)

  def heartbeat(self) -> None:
    with self._lock:
      self._ping += 1
      self._write(f"PING {self._ping}")
      try:
        tokens = self._expect(time.monotonic() + self.ack_timeout_s, f"PONG {self._ping}")
      except LinkLost:
        self.stop("link lost (heartbeat)")
        raise
      self._check(tokens, "PONG", self._ping)

  def stop(self, reason: str = "stop") -> None:
    """E-stop: STOP goes out at once, without waiting for the lock a blocked command may hold."""
    self.stopped = self.stopped or reason
    try:
      self.conn.write(b"STOP\n")
      self.conn.flush()
    except Exception:  # noqa: BLE001 -- the link may be what failed; the device's own watchdog then stops it
      pass

  def close(self) -> None:
    try:
      self.conn.close()
    except Exception:  # noqa: BLE001
      pass
