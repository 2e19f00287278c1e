"""Wheel odometry input: speed and yaw-rate lines from the vehicle, over UDP or a serial port.

Vehicles report wheel odometry in many ways (CAN, ISOBUS, a PLC). The appliance takes one
documented line format, which a small bridge on the vehicle side can produce:

    $SEEWO,<device_time_s>,<speed_mps>,<yaw_rate_rps>*HH\\r\\n

- `device_time_s`: the vehicle's own clock (any epoch), seconds; empty when it has none;
- `speed_mps`: forward speed, negative when reversing;
- `yaw_rate_rps`: counter-clockwise positive, radians per second (empty when the vehicle
  only measures speed: the IMU then gives the heading change);
- `HH`: the NMEA checksum, two hex digits of the XOR of every byte between `$` and `*`.

Transports, chosen by `url`:
- `udp://HOST:PORT` (e.g. `udp://0.0.0.0:5606`): one or more lines per datagram;
- `serial:///dev/ttyUSB0?baud=115200`: lines on a serial port (pyserial).

A line that does not parse, or whose checksum is wrong, is counted and skipped, never fatal.
A serial port that vanishes raises DeviceError, so the sensor thread reopens it. UDP has no
connection to lose, so silence is the fault: no valid line for `stall_timeout_s` (after the
first one) raises DeviceError too, and the thread records the gap until lines come back.
"""

from __future__ import annotations

import math
import socket
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import parse_qs, urlparse

from seetree_appliance.errors import ConfigError, DeviceError
from seetree_appliance.sensors.samples import WheelOdometry

TALKER = "SEEWO"
MAX_LINE_BYTES = 256  # anything longer is garbage (a line is ~40 bytes)
MAX_SPEED_MPS = 20.0  # plausibility limits: an orchard vehicle never exceeds these
MAX_YAW_RATE_RPS = 5.0
DEFAULT_UDP_PORT = 5606


def checksum(body: str) -> str:
    """NMEA checksum of the text between '$' and '*'."""
    c = 0
    for b in body.encode("ascii"):
        c ^= b
    return f"{c:02X}"


def format_line(device_time_s: float | None, speed_mps: float, yaw_rate_rps: float | None) -> bytes:
    """One wheel-odometry sentence. `repr` of a float round-trips exactly, so nothing is lost."""
    fields = ["" if device_time_s is None else repr(float(device_time_s)), repr(float(speed_mps)),
              "" if yaw_rate_rps is None else repr(float(yaw_rate_rps))]
    body = TALKER + "," + ",".join(fields)
    return f"${body}*{checksum(body)}\r\n".encode("ascii")


class LineError(ValueError):
    """Why one line was skipped (counted by reason in the driver's stats)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def parse_line(line: bytes, receipt_s: float) -> WheelOdometry:
    """A WheelOdometry from one sentence, or LineError naming the reason it was rejected."""
    if len(line) > MAX_LINE_BYTES:
        raise LineError("too_long")
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        raise LineError("not_ascii") from None
    if not text.startswith("$") or "*" not in text:
        raise LineError("not_a_sentence")
    body, _, given = text[1:].rpartition("*")
    if given.upper() != checksum(body):
        raise LineError("bad_checksum")
    parts = body.split(",")
    if parts[0] != TALKER:
        raise LineError("other_sentence")
    if len(parts) != 4:
        raise LineError("wrong_field_count")
    try:
        device_time = float(parts[1]) if parts[1] else None
        speed = float(parts[2])
        yaw_rate = float(parts[3]) if parts[3] else float("nan")
    except ValueError:
        raise LineError("not_a_number") from None
    if not math.isfinite(speed) or abs(speed) > MAX_SPEED_MPS:
        raise LineError("implausible_speed")
    if parts[3] and (not math.isfinite(yaw_rate) or abs(yaw_rate) > MAX_YAW_RATE_RPS):
        raise LineError("implausible_yaw_rate")
    if device_time is not None and not math.isfinite(device_time):
        raise LineError("not_a_number")
    return WheelOdometry(receipt_s, device_time, speed, yaw_rate)


@dataclass(frozen=True)
class WheelEndpoint:
    kind: str  # "udp" or "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 115200

    @classmethod
    def parse(cls, url: str, source: str = "wheel odometry settings") -> "WheelEndpoint":
        u = urlparse(url)
        if u.scheme == "udp":
            try:
                port = u.port if u.port is not None else DEFAULT_UDP_PORT
            except ValueError:
                port = -1
            if not 0 <= port <= 65535:
                raise ConfigError(source, f"{url!r} has no valid port (0..65535)", section="sensors.wheel", key="url")
            return cls("udp", host=u.hostname or "0.0.0.0", port=port)
        if u.scheme == "serial":
            if not u.path:
                raise ConfigError(source, f"{url!r} names no device; e.g. serial:///dev/ttyUSB0?baud=115200",
                                  section="sensors.wheel", key="url")
            baud_text = parse_qs(u.query).get("baud", ["115200"])[0]
            if not baud_text.isdigit() or int(baud_text) <= 0:
                raise ConfigError(source, f"{url!r}: baud must be a positive whole number", section="sensors.wheel",
                                  key="url")
            return cls("serial", device=u.path, baud=int(baud_text))
        raise ConfigError(source, f"{url!r}: use udp://HOST:PORT or serial:///dev/DEVICE?baud=N",
                          section="sensors.wheel", key="url")


class WheelSource:
    """SensorSource for the wheel-odometry line input (see the module docstring)."""

    def __init__(self, url: str, stall_timeout_s: float = 1.0) -> None:
        if stall_timeout_s <= 0:
            raise ValueError(f"stall_timeout_s must be > 0 (got {stall_timeout_s})")
        self.stall_timeout_s = float(stall_timeout_s)
        self._last_valid_s: float | None = None
        self._first_port = 0
        self.endpoint = WheelEndpoint.parse(url)
        self.name = f"wheel {url}"
        self._clock: Callable[[], float] | None = None
        self._sock: socket.socket | None = None
        self._serial = None
        self._buffer = b""
        self._pending: deque = deque()
        self.rejected: dict[str, int] = {}
        self.lines = 0

    @property
    def bound_port(self) -> int:
        """The UDP port actually bound (useful with port 0 in tests)."""
        return self._sock.getsockname()[1] if self._sock is not None else 0

    def open(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self._buffer = b""
        ep = self.endpoint
        if ep.kind == "udp":
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            # Port 0 picks a free port once; a reopen keeps it, so the sender's target stays valid.
            port = self._first_port if ep.port == 0 and self._first_port else ep.port
            try:
                sock.bind((ep.host, port))
            except OSError as exc:
                sock.close()
                raise DeviceError(self.name, f"cannot listen on UDP {ep.host}:{ep.port} ({exc.strerror})",
                                  hint="Another program may hold the port; pick another in [sensors.wheel] url.") from None
            self._sock = sock
            self._first_port = sock.getsockname()[1]
            return
        import serial

        try:
            self._serial = serial.Serial(ep.device, ep.baud, timeout=0.05)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(self.name, f"cannot open {ep.device} ({exc})",
                              hint="Check the cable, that the user is in the dialout group, and the udev rule.") from None

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._serial is not None:
            try:
                self._serial.close()
            finally:
                self._serial = None

    def read(self, timeout_s: float) -> WheelOdometry | None:
        if self._pending:
            return self._pending.popleft()
        chunk = self._receive(timeout_s)
        if not chunk:
            self._check_stall()
            return None
        receipt = self._clock()
        self._buffer += chunk
        *lines, self._buffer = self._buffer.split(b"\n")
        if len(self._buffer) > MAX_LINE_BYTES:  # a stream with no newline: garbage, start afresh
            self._reject("too_long")
            self._buffer = b""
        for line in lines:
            if not line.strip():
                continue
            self.lines += 1
            try:
                self._pending.append(parse_line(line, receipt))
            except LineError as exc:
                self._reject(exc.reason)
        if self._pending:
            self._last_valid_s = receipt
            return self._pending.popleft()
        self._check_stall()
        return None

    def _check_stall(self) -> None:
        """Silence after data is the UDP bridge's unplug: raise, so the thread reports the gap."""
        if self._last_valid_s is not None and self._clock() - self._last_valid_s > self.stall_timeout_s:
            silent_s = self._clock() - self._last_valid_s
            self._last_valid_s = None  # one error per silence; the next line starts afresh
            raise DeviceError(self.name, f"no valid odometry line for {silent_s:.1f} s",
                              hint="Check the vehicle bridge and the cable or network to it.")

    def _receive(self, timeout_s: float) -> bytes:
        if self._sock is not None:
            self._sock.settimeout(max(timeout_s, 1e-3))
            try:
                data = self._sock.recv(4096)
            except socket.timeout:
                return b""
            except OSError as exc:
                raise DeviceError(self.name, f"UDP receive failed ({exc.strerror})") from None
            # A datagram is whole: a last line without a newline is still a line.
            return data if data.endswith(b"\n") else data + b"\n"
        if self._serial is None:
            raise DeviceError(self.name, "not open")
        import serial

        try:
            self._serial.timeout = max(timeout_s, 1e-3)
            return self._serial.read(max(1, self._serial.in_waiting or 1)) + self._serial.read(self._serial.in_waiting)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(self.name, f"{self.endpoint.device} stopped answering ({exc})",
                              hint="Was the cable unplugged?") from None

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def stats(self) -> dict:
        return {"lines": self.lines, "rejected": dict(self.rejected)}
