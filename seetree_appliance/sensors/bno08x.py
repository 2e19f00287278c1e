"""BNO08x (BNO085) orientation: the rotation vector through adafruit_bno08x, as map-frame headings.

    source = Bno08xSource(interface="uart", port="/dev/ttyTHS0", rate_hz=100.0,
                          yaw_offset_rad=0.066, magnetic_declination_rad=0.27)
    thread = SensorThread(source).start()       # Orientation samples at 100 Hz
    source = Bno08xSource.from_config(app_config.imu)   # the same from [imu]

Transports (both through the real adafruit_bno08x library):

- UART (SHTP over UART, PS1 high / PS0 low, 3000000 baud): `adafruit_bno08x.uart.BNO08X_UART`
  is handed `ShtpUart`, a thin adapter over a pyserial port giving it the `read(n)`,
  `write(b)` and `in_waiting` it expects. The adapter never returns an empty read (the
  library indexes `data[0]` and spins forever on b""); it waits, and gives up at the open
  deadline, when the open is abandoned, or when the port vanishes. While streaming it hands the
  library one SHTP frame (0x7E .. 0x7E) at a time, so a frame that garbage has corrupted makes
  the library raise (which is counted) instead of swallowing the frames after it.
- I2C (Blinka): `adafruit_bno08x.i2c.BNO08X_I2C` on `/dev/i2c-N`, imported lazily; a machine
  without Blinka or without that bus gets a DeviceError saying what to install or check.

Opening runs the library's constructor (soft reset, product-ID request) and `enable_feature`
in a helper thread and waits at most `open_timeout_s`: the library's UART constructor loops
forever when nothing answers (wrong wiring, PS0/PS1 set for UART-RVC, no power). On timeout the
adapter is told to give up, so the helper thread ends too (within the library's longest
sleep, 0.5 s) and the caller gets a DeviceError naming the port and what to check.

Samples: one `Orientation` per rotation-vector (0x05) or game-rotation-vector (0x08) report.
The library keeps only the latest reading and drops the report's accuracy estimate and time
stamps, so the driver reads packets itself with the library's `_read_packet` (framing, byte
unstuffing, SHTP header) and `_separate_batch` (splitting a packet into reports), and decodes
each report with the library's `_parse_sensor_report_data` (Q14 quaternion, status bits) plus
the report fields the library ignores:

- yaw: the sensor's x axis about "up", counter-clockwise from (magnetic) east: the BNO08x world
  frame is east-north-up, so yaw = atan2(2(r k + i j), 1 - 2(j^2 + k^2));
- heading_map_rad = wrap(yaw - magnetic_declination_rad + yaw_offset_rad): true north is the
  declination (east-positive) clockwise of magnetic north, which is counter-clockwise minus;
  `yaw_offset_rad` takes the mounting error and the map grid's convergence (as
  `ImuConfig.heading_in_map_deg`, the one definition the calibration helper inverts);
- accuracy_rad: the rotation vector's heading accuracy estimate (Q12 radians; None for the game
  vector, which has no north); status: the report's accuracy status bits (0 unreliable .. 3 high);
- device_time_s: the SH-2 sample time on the receipt clock: receipt of the packet minus the
  packet's base timestamp reference (0xFB), plus any timestamp rebase (0xFA) and the report's
  delay field (all in 100 us), as CEVA's sh2 library computes it.

Faults: a frame the library rejects (bad protocol byte, wrong length, no end flag, unknown
report) and bytes outside frames are counted in `stats()` and skipped. A port that vanishes
raises DeviceError (the thread reopens). A device that resets itself mid-run (it re-advertises
and reports "reset complete") gets its feature re-enabled in place; a device that stops
reporting for `stall_timeout_s` raises DeviceError so the thread reopens it.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from struct import error as StructError
from struct import unpack_from
from typing import Any

from seetree_appliance.errors import DeviceError
from seetree_appliance.sensors.samples import Orientation
from seetree_appliance.sensors.thread import port_present

logger = logging.getLogger("seetree.sensors.bno08x")

ROTATION_VECTOR = 0x05
GAME_ROTATION_VECTOR = 0x08
REPORTS = {"rotation_vector": ROTATION_VECTOR, "game_rotation_vector": GAME_ROTATION_VECTOR}
BASE_TIMESTAMP = 0xFB
TIMESTAMP_REBASE = 0xFA
GET_FEATURE_RESPONSE = 0xFC
CHANNEL_COMMAND, CHANNEL_EXECUTABLE, CHANNEL_CONTROL = 0, 1, 2
CHANNEL_REPORTS, CHANNEL_WAKE_REPORTS = 3, 4
EXE_RESET_COMPLETE = 0x01
TICK_S = 1e-4  # SH-2 timestamps, delays and rebases are in 100 us
ACCURACY_Q12 = 2.0 ** -12
FLAG, ESCAPE = 0x7E, 0x7D
MAX_FRAME_BYTES = 1100  # a stuffed 512-byte SHTP packet; anything longer is garbage
DEFAULT_BAUD = 3_000_000
MIN_RATE_HZ = 1.0
MAX_RATE_HZ = 400.0

UART_HINT = ("Check the wiring: the host's TX (Jetson header pin 8) to the BNO08x's SCL pin, which is "
             "its RX in UART mode, and the host's RX (pin 10) to its SDA pin (its TX): crossed; PS1 high "
             "and PS0 low select UART-SHTP (PS0 high with PS1 low is UART-RVC, which streams 0xAA frames "
             "and never answers; both low is I2C); 3.3 V on VIN and a common ground; the port at "
             f"{DEFAULT_BAUD} baud; and that no other program holds the port.")
I2C_HINT = ("Check the wiring (SDA, SCL, 3.3 V, ground; PS0 and PS1 both low select I2C), the address "
            "(0x4A, or 0x4B with the DI/ADR jumper) and `i2cdetect -y <bus>`.")


def quaternion_yaw(i: float, j: float, k: float, real: float) -> float:
    """Rotation about z (up) of the sensor's x axis, counter-clockwise, radians (ZYX yaw)."""
    return math.atan2(2.0 * (real * k + i * j), 1.0 - 2.0 * (j * j + k * k))


def safe_interval_us(interval_us: int) -> int:
    """`interval_us`, or the nearest shorter one none of whose bytes is 0x7D or 0x7E.

    adafruit_bno08x's UART `_send_packet` writes the packet without byte stuffing, so a
    Set Feature whose interval holds a flag or escape byte would reach the sensor mangled
    (e.g. 32000 us = 0x7D00, 31.25 Hz). A microsecond or two shorter is the same rate.
    """
    while any(b in (FLAG, ESCAPE) for b in interval_us.to_bytes(4, "little")):
        interval_us -= 1
    return interval_us


def wrap_angle(a: float) -> float:
    """Wrap to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PortGone(Exception):
    """The serial port vanished (unplugged) or failed."""


class OpenAbandoned(Exception):
    """The open deadline passed or the open was abandoned: the library's wait ends here."""


class FrameOverrun(Exception):
    """The library asked for more bytes than the frame holds (a corrupted length field)."""


# --------------------------------------------------------------------------------------------
# UART: the `uart` object BNO08X_UART drives, over pyserial
# --------------------------------------------------------------------------------------------
class ShtpUart:
    """`read(n)`, `write(b)` and `in_waiting` for `BNO08X_UART`, over a pyserial port.

    Two modes. While opening (`frame_mode` False) it is a byte stream whose reads wait for data
    (never returning b"") until `deadline` (time.monotonic), `abandon()` or the port vanishing,
    each of which raises. While streaming (`frame_mode` True) the driver finds one complete
    SHTP-UART frame with `next_frame`, presents it with `present`, and the library's reads are
    served from that frame only: reading past its end raises FrameOverrun.
    """

    POLL_S = 0.05  # longest single wait, so that abandon() is noticed promptly

    def __init__(self, port: str, baudrate: int = DEFAULT_BAUD, *, device: str = "") -> None:
        self.port = port
        self.baudrate = baudrate
        self.device = device or f"imu {port}"
        self.deadline: float | None = None
        self.frame_mode = False
        self.garbage_bytes = 0
        self.oversize_frames = 0
        self.first_bytes = bytearray()  # what the device sent first: tells RVC mode or a wrong baud rate
        self._serial = None
        self._fd = -1
        self._abandoned = threading.Event()
        self._lock = threading.Lock()
        self._rx = bytearray()
        self._rx_base = 0  # absolute stream index of _rx[0]
        self._fills: deque = deque()  # (absolute end index, time.monotonic of the read)
        self._frame = b""
        self._pos = 0

    # -- port ---------------------------------------------------------------------------------
    def open(self) -> None:
        import serial

        try:
            self._serial = serial.Serial(self.port, self.baudrate, timeout=0, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(self.device, f"cannot open {self.port} ({exc})",
                              hint="Check that the device exists (is it plugged in?), that the user is in "
                                   "the dialout group, and the udev rule.") from None
        self._fd = self._serial.fileno()

    def abandon(self) -> None:
        """Make every wait give up (another thread: the open timed out, or close())."""
        self._abandoned.set()

    @property
    def abandoned(self) -> bool:
        return self._abandoned.is_set()

    def close(self) -> None:
        self.abandon()
        with self._lock:
            ser, self._serial, self._fd = self._serial, None, -1
        if ser is not None:
            try:
                ser.close()
            except Exception as exc:  # a vanished port can fail to close; it is gone either way
                logger.debug("%s: close failed: %s", self.device, exc)

    # -- what the library calls -------------------------------------------------------------------
    def write(self, data) -> int | None:
        self._check_abandoned()
        ser = self._serial
        if ser is None:
            raise PortGone(f"{self.port} is closed")
        import serial

        try:
            return ser.write(data)
        except (serial.SerialException, OSError) as exc:
            raise PortGone(f"writing to {self.port} failed ({exc})") from None

    def read(self, n: int = 1) -> bytes:
        if self.frame_mode:
            end = self._pos + n
            if end > len(self._frame):
                raise FrameOverrun(f"the library wants byte {end} of a {len(self._frame)}-byte frame")
            out = self._frame[self._pos:end]
            self._pos = end
            return out
        while not self._rx:
            self._check_abandoned()
            self._fill(self._wait_s())
        out = bytes(self._rx[:n])
        self._consume(len(out))
        return out

    @property
    def in_waiting(self) -> int:
        if self.frame_mode:
            return len(self._frame) - self._pos
        self._check_abandoned()
        self._fill(0.0)
        if len(self._rx) < 4:  # the library spins on this: wait a little rather than burn a core
            self._fill(min(0.001, self._wait_s()))
        return len(self._rx)

    # -- streaming ------------------------------------------------------------------------------
    def next_frame(self, deadline: float) -> tuple[bytes, float] | None:
        """The next complete frame (flag to flag) and when it was read, or None at `deadline`."""
        while True:
            found = self._find_frame()
            if found is not None:
                return found
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._fill(min(left, self.POLL_S))

    def present(self, frame: bytes) -> None:
        self._frame, self._pos = frame, 0

    def done(self, frame: bytes, accepted: bool) -> None:
        """Drop `frame` from the buffer; a rejected frame's closing flag may open the next frame."""
        self._frame, self._pos = b"", 0
        self._consume(len(frame) if accepted else len(frame) - 1)

    def _find_frame(self) -> tuple[bytes, float] | None:
        rx = self._rx
        start = rx.find(FLAG)
        if start < 0:
            if len(rx) > 0:
                self.garbage_bytes += len(rx)
                self._consume(len(rx))
            return None
        if start > 0:
            self.garbage_bytes += start
            self._consume(start)
        run = 0  # idle flags: the frame opens at the last one
        while run + 1 < len(rx) and rx[run + 1] == FLAG:
            run += 1
        if run:
            self._consume(run)
        end = rx.find(FLAG, 1)
        if end < 0:
            if len(rx) > MAX_FRAME_BYTES:
                self.oversize_frames += 1
                self.garbage_bytes += len(rx)
                self._consume(len(rx))
            return None
        return bytes(rx[:end + 1]), self._arrival(self._rx_base + end)

    # -- buffer ---------------------------------------------------------------------------------
    def _wait_s(self) -> float:
        if self.deadline is None:
            return self.POLL_S
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise OpenAbandoned(f"no answer from {self.port} before the open deadline")
        return min(left, self.POLL_S)

    def _check_abandoned(self) -> None:
        if self._abandoned.is_set():
            raise OpenAbandoned(f"{self.port}: the open was abandoned")
        if not self.frame_mode and self.deadline is not None and time.monotonic() > self.deadline:
            raise OpenAbandoned(f"no answer from {self.port} before the open deadline")

    def _fill(self, timeout_s: float) -> None:
        fd = self._fd
        if fd < 0:
            raise PortGone(f"{self.port} is closed")
        try:
            ready, _, _ = select.select([fd], [], [], max(0.0, timeout_s))
            if not ready:
                return
            data = os.read(fd, 4096)
        except (OSError, ValueError) as exc:  # EIO: the other end of the line is gone
            raise PortGone(f"{self.port} stopped answering ({exc})") from None
        if not data:
            raise PortGone(f"{self.port} reports data but returned none (unplugged?)")
        if len(self.first_bytes) < 512:
            self.first_bytes += data[:512 - len(self.first_bytes)]
        self._rx += data
        self._fills.append((self._rx_base + len(self._rx), time.monotonic()))

    def _consume(self, n: int) -> None:
        del self._rx[:n]
        self._rx_base += n
        while len(self._fills) > 1 and self._fills[0][0] <= self._rx_base:
            self._fills.popleft()

    def _arrival(self, index: int) -> float:
        for end, t in self._fills:
            if end > index:
                return t
        return time.monotonic()


@functools.lru_cache(maxsize=1)
def _uart_library():
    from adafruit_bno08x import BNO_CHANNEL_EXE, BNO_CHANNEL_SHTP_COMMAND
    from adafruit_bno08x.uart import BNO08X_UART

    class QuietBno08xUart(BNO08X_UART):
        """BNO08X_UART whose soft reset does not print to stdout, and that keeps the interval
        the device granted in its Get Feature Response."""

        granted_interval_us: int | None = None

        def soft_reset(self) -> None:
            # adafruit_bno08x.uart.BNO08X_UART.soft_reset, step for step, without its print()s
            self._send_packet(BNO_CHANNEL_SHTP_COMMAND, bytearray([0, 1]))
            time.sleep(0.5)
            while True:  # the SHTP advertisement answers the request
                packet = self._read_packet()
                if packet.channel_number == BNO_CHANNEL_SHTP_COMMAND:
                    break
            data = bytearray([1])
            self._send_packet(BNO_CHANNEL_EXE, data)
            time.sleep(0.5)
            self._send_packet(BNO_CHANNEL_EXE, data)
            time.sleep(0.5)

        def _handle_control_report(self, report_id: int, report_bytes: bytearray) -> None:
            if report_id == GET_FEATURE_RESPONSE:
                self.granted_interval_us = unpack_from("<I", report_bytes, 5)[0]
            super()._handle_control_report(report_id, report_bytes)

    return QuietBno08xUart


# --------------------------------------------------------------------------------------------
# I2C: Blinka, imported only when asked for
# --------------------------------------------------------------------------------------------
def open_i2c_bus(bus: int, device: str, frequency_hz: int = 400_000):
    """A busio.I2C on /dev/i2c-`bus` (like adafruit_extended_bus.ExtendedI2C), or DeviceError."""
    try:
        import busio
        from adafruit_blinka.microcontroller.generic_linux.i2c import I2C as LinuxI2C
    except Exception as exc:  # ImportError, or Blinka's own errors on an unknown board
        raise DeviceError(device, f"I2C needs Adafruit Blinka, which failed to load ({type(exc).__name__}: {exc})",
                          hint="Install it with `pip install adafruit-blinka` (on a Jetson also `Jetson.GPIO`), "
                               "or wire the BNO085 for UART and set [imu] interface = \"uart\".") from None
    path = f"/dev/i2c-{bus}"
    if not os.path.exists(path):
        raise DeviceError(device, f"{path} does not exist",
                          hint="Check [imu] i2c_bus (the Orin NX header pins 3/5 are bus 7), that the "
                               "i2c-dev module is loaded, and the user is in the i2c group.")

    class BusI2C(busio.I2C):
        def __init__(self) -> None:  # busio.I2C.init picks the bus from pins; this names it
            self._i2c = LinuxI2C(bus, mode=LinuxI2C.MASTER, baudrate=frequency_hz)
            self._lock = threading.RLock()

    try:
        return BusI2C()
    except Exception as exc:
        raise DeviceError(device, f"cannot open {path} ({exc})", hint=I2C_HINT) from None


@functools.lru_cache(maxsize=1)
def _i2c_library():
    from adafruit_bno08x.i2c import BNO08X_I2C

    class Bno08xI2c(BNO08X_I2C):
        granted_interval_us: int | None = None

        def _handle_control_report(self, report_id: int, report_bytes: bytearray) -> None:
            if report_id == GET_FEATURE_RESPONSE:
                self.granted_interval_us = unpack_from("<I", report_bytes, 5)[0]
            super()._handle_control_report(report_id, report_bytes)

    return Bno08xI2c


# --------------------------------------------------------------------------------------------
# the SensorSource
# --------------------------------------------------------------------------------------------
class Bno08xSource:
    """SensorSource for a BNO08x: Orientation samples from its (game) rotation vector."""

    def __init__(self, *, interface: str = "uart", port: str = "/dev/ttyTHS0", baudrate: int = DEFAULT_BAUD,
                 i2c_bus: int = 7, i2c_address: int = 0x4A, report: str = "rotation_vector",
                 rate_hz: float = 100.0, yaw_offset_rad: float = 0.0, magnetic_declination_rad: float = 0.0,
                 open_timeout_s: float = 5.0, stall_timeout_s: float = 1.0,
                 i2c_bus_factory: Callable[[], Any] | None = None) -> None:
        if interface not in ("uart", "i2c"):
            raise ValueError(f"interface must be 'uart' or 'i2c' (got {interface!r})")
        if report not in REPORTS:
            raise ValueError(f"report must be one of {sorted(REPORTS)} (got {report!r})")
        if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"rate_hz must be within {MIN_RATE_HZ}..{MAX_RATE_HZ} (got {rate_hz})")
        if open_timeout_s <= 0 or stall_timeout_s <= 0:
            raise ValueError("open_timeout_s and stall_timeout_s must be positive")
        self.interface = interface
        self.port = port
        self.baudrate = int(baudrate)
        self.i2c_bus = int(i2c_bus)
        self.i2c_address = int(i2c_address)
        self.report = report
        self.report_id = REPORTS[report]
        self.rate_hz = float(rate_hz)
        self.interval_us = safe_interval_us(round(1e6 / self.rate_hz))
        self.yaw_offset_rad = float(yaw_offset_rad)
        self.magnetic_declination_rad = float(magnetic_declination_rad)
        self.open_timeout_s = float(open_timeout_s)
        self.stall_timeout_s = float(stall_timeout_s)
        self._i2c_bus_factory = i2c_bus_factory
        self.name = f"imu {port}" if interface == "uart" else f"imu i2c-{i2c_bus}@0x{i2c_address:02X}"
        self._clock: Callable[[], float] = time.monotonic
        self._uart: ShtpUart | None = None
        self._bno = None
        self._helper: threading.Thread | None = None
        self._open_done: threading.Event | None = None
        self._aborting = False
        self._pending: deque = deque()
        self._last_report_s = 0.0
        self._reset_at_s: float | None = None
        self._counts = {"reports": 0, "malformed_packets": 0, "implausible_reports": 0, "other_reports": 0,
                        "device_resets": 0, "stalls": 0, "opens": 0, "open_failures": 0}
        self._garbage_bytes_closed = 0  # from ports already closed
        self._reset_gaps_s: deque = deque(maxlen=32)
        self._last: Orientation | None = None
        self._last_open_s: float | None = None
        self._granted_interval_us: int | None = None
        self._last_malformed = ""

    @classmethod
    def from_config(cls, cfg, *, grid_convergence_deg: float = 0.0, **overrides) -> Bno08xSource:
        """From an `ImuConfig` ([imu]); the heading offset is `cfg.heading_in_map_deg`'s."""
        offset_deg = cfg.heading_in_map_deg(0.0, grid_convergence_deg) + cfg.magnetic_declination_deg
        kwargs = dict(interface=cfg.interface, port=cfg.uart_device, i2c_bus=cfg.i2c_bus,
                      i2c_address=cfg.i2c_address, report=cfg.report, rate_hz=cfg.rate_hz,
                      yaw_offset_rad=math.radians(offset_deg),
                      magnetic_declination_rad=math.radians(cfg.magnetic_declination_deg))
        kwargs.update(overrides)
        return cls(**kwargs)

    # -- heading ---------------------------------------------------------------------------------
    def heading_map_rad(self, yaw_rad: float) -> float:
        """Map-frame heading (CCW from grid east, wrapped) of a sensor yaw (CCW from magnetic east)."""
        return wrap_angle(yaw_rad - self.magnetic_declination_rad + self.yaw_offset_rad)

    # -- open / close -------------------------------------------------------------------------------
    def present(self) -> bool | None:
        """Whether the UART's device node is there (for the sensor thread's hotplug check); None
        on I2C, whose bus stays whether or not the sensor answers."""
        return port_present(self.port) if self.interface == "uart" else None

    def open(self, clock: Callable[[], float]) -> None:
        self.close()
        self._clock = clock
        self._pending.clear()
        started = time.monotonic()
        deadline = started + self.open_timeout_s
        uart = ShtpUart(self.port, self.baudrate, device=self.name) if self.interface == "uart" else None
        if uart is not None:
            uart.deadline = deadline
        result: dict[str, Any] = {}
        done = threading.Event()

        def connect() -> None:
            try:
                bno = self._connect(uart)
                if uart is not None and uart.abandoned:  # too late: open() has given up
                    uart.close()
                else:
                    result["bno"] = bno
            except BaseException as exc:  # handed to open(); nothing may escape a helper thread
                result["error"] = exc
                if uart is not None:
                    uart.close()
            finally:
                done.set()

        helper = threading.Thread(target=connect, name=f"bno08x-open {self.name}", daemon=True)
        self._helper = helper
        self._open_done = done
        self._aborting = False
        helper.start()
        finished = done.wait(self.open_timeout_s)
        if not finished or self._aborting:
            if uart is not None:
                uart.abandon()  # the helper's next read or write raises; it closes the port
            helper.join(0.1)
            if uart is not None and "bno" in result:  # it finished just as the wait ended
                uart.close()
            self._counts["open_failures"] += 1
            if self._aborting:
                raise DeviceError(self.name, "opening abandoned (stopping)")
            where = f"on {self.port}" if uart is not None else f"on I2C bus {self.i2c_bus} at 0x{self.i2c_address:02X}"
            raise DeviceError(self.name, f"no answer from the BNO08x {where} within {self.open_timeout_s:.1f} s"
                              + (self._heard(uart) if uart is not None else ""),
                              hint=UART_HINT if uart is not None else I2C_HINT)
        error = result.get("error")
        if error is not None:
            self._counts["open_failures"] += 1
            raise self._open_error(error, uart) from None
        self._uart = uart
        self._bno = result["bno"]
        self._granted_interval_us = getattr(self._bno, "granted_interval_us", None)
        self._last_open_s = time.monotonic() - started
        self._last_report_s = time.monotonic()
        self._reset_at_s = None
        self._counts["opens"] += 1
        if uart is not None:
            uart.deadline = None
            uart.frame_mode = True

    @staticmethod
    def _heard(uart: ShtpUart) -> str:
        """What the line carried while the open waited, for the error message."""
        seen = bytes(uart.first_bytes)
        if not seen:
            return " (nothing at all was received)"
        if b"\xaa\xaa" in seen:
            return (" (it sends UART-RVC frames, 0xAA 0xAA ...: PS0 is high, selecting RVC mode; "
                    "this driver needs UART-SHTP, PS1 high and PS0 low)")
        if FLAG not in seen:
            return f" ({len(seen)}+ bytes received, none an SHTP frame flag 0x7E: a wrong baud rate?)"
        return f" ({len(seen)}+ bytes received, but no SHTP answer to the reset and product-ID request)"

    def abort(self) -> None:
        """Make an open() in progress (another thread) give up now, e.g. when stopping."""
        self._aborting = True
        done = self._open_done
        if done is not None:
            done.set()

    def _connect(self, uart: ShtpUart | None):
        if uart is not None:
            uart.open()
            bno = _uart_library()(uart)
        else:
            i2c = self._i2c_bus_factory() if self._i2c_bus_factory is not None else \
                open_i2c_bus(self.i2c_bus, self.name)
            try:
                bno = _i2c_library()(i2c, address=self.i2c_address)
            except ValueError as exc:  # adafruit_bus_device: "No I2C device at address"
                raise DeviceError(self.name, str(exc), hint=I2C_HINT) from None
        bno.enable_feature(self.report_id, self.interval_us)
        return bno

    def _open_error(self, exc: BaseException, uart: ShtpUart | None) -> DeviceError:
        if isinstance(exc, DeviceError):
            return exc
        hint = UART_HINT if self.interface == "uart" else I2C_HINT
        heard = self._heard(uart) if uart is not None else ""
        if isinstance(exc, PortGone):
            return DeviceError(self.name, f"the port vanished while opening ({exc})", hint="Was it unplugged?")
        if isinstance(exc, OpenAbandoned):
            return DeviceError(self.name, f"no answer from the BNO08x within {self.open_timeout_s:.1f} s{heard}",
                               hint=hint)
        text = str(exc.args[0]) if exc.args else ""
        if isinstance(exc, RuntimeError) and "enable feature" in text:
            return DeviceError(self.name, f"the BNO08x answered but did not enable the {self.report} report",
                               hint="Is it a BNO080/085/086? " + hint)
        if isinstance(exc, RuntimeError) and "read ID" in text:
            return DeviceError(self.name, f"the BNO08x did not answer the product-ID request{heard}", hint=hint)
        return DeviceError(self.name, f"opening failed ({type(exc).__name__}: {exc}){heard}", hint=hint)

    def close(self) -> None:
        uart, self._uart = self._uart, None
        self._bno = None
        if uart is not None:
            self._garbage_bytes_closed += uart.garbage_bytes
            uart.close()
        helper = self._helper
        if helper is not None and helper is not threading.current_thread():
            helper.join(1.0)  # a timed-out helper ends within the library's 0.5 s sleep
            if not helper.is_alive():
                self._helper = None

    @property
    def helper_alive(self) -> bool:
        """True while a (timed-out) open helper thread is still winding down."""
        return self._helper is not None and self._helper.is_alive()

    # -- read ----------------------------------------------------------------------------------
    def read(self, timeout_s: float) -> Orientation | None:
        if self._pending:
            return self._pending.popleft()
        if self._bno is None:
            raise DeviceError(self.name, "not open")
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            got = self._next_packet(deadline)
            if got is None:
                break
            packet, receipt = got
            self._handle_packet(packet, receipt)
            if self._pending:
                return self._pending.popleft()
            if time.monotonic() >= deadline:  # a stream of other packets must not hold read() longer
                break
        silent_s = time.monotonic() - self._last_report_s
        if silent_s > self.stall_timeout_s:
            self._counts["stalls"] += 1
            raise DeviceError(self.name, f"no {self.report} report for {silent_s:.1f} s",
                              hint="The BNO08x stopped reporting; reopening it.")
        return None

    def _next_packet(self, deadline: float):
        """(Packet, receipt_s) or None at the deadline; DeviceError when the device is gone."""
        if self._uart is not None:
            return self._next_uart_packet(deadline)
        return self._next_i2c_packet(deadline)

    def _next_uart_packet(self, deadline: float):
        uart = self._uart
        while True:
            try:
                found = uart.next_frame(deadline)
            except PortGone as exc:
                raise DeviceError(self.name, str(exc), hint="Was the cable unplugged?") from None
            if found is None:
                return None
            frame, arrived = found
            uart.present(frame)
            try:
                packet = self._bno._read_packet()
            except Exception as exc:
                # What the library raises on a bad frame: RuntimeError (protocol byte, no end flag),
                # PacketError (zero length), FrameOverrun (length past the frame), IndexError.
                self._malformed(exc)
                uart.done(frame, accepted=False)
                if time.monotonic() >= deadline:  # a flood of garbage frames: give the thread its turn
                    return None
                continue
            uart.done(frame, accepted=True)
            return packet, self._receipt(arrived)

    def _next_i2c_packet(self, deadline: float):
        from adafruit_bno08x import PacketError

        while True:
            try:
                packet = self._bno._read_packet()
                return packet, self._clock()
            except PacketError:
                pass  # nothing waiting
            except OSError as exc:
                raise DeviceError(self.name, f"I2C transfer failed ({exc})", hint=I2C_HINT) from None
            except (RuntimeError, IndexError, KeyError, ValueError, StructError) as exc:
                self._malformed(exc)
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            time.sleep(min(left, 0.001))  # no data-ready pin: poll the bus at 1 kHz

    def _receipt(self, arrived_monotonic: float) -> float:
        """A time.monotonic reading on the clock open() was given (the same clock by default)."""
        if self._clock is time.monotonic:
            return arrived_monotonic
        return self._clock() - (time.monotonic() - arrived_monotonic)

    def _malformed(self, exc: BaseException) -> None:
        self._counts["malformed_packets"] += 1
        self._last_malformed = f"{type(exc).__name__}: {exc}"

    # -- packets ---------------------------------------------------------------------------------
    def _handle_packet(self, packet, receipt: float) -> None:
        import adafruit_bno08x as lib

        channel = packet.channel_number
        if channel == CHANNEL_EXECUTABLE:
            if packet.header.data_length >= 1 and packet.data[0] == EXE_RESET_COMPLETE:
                self._device_reset()
            return
        if channel == CHANNEL_COMMAND:
            return  # the advertisement that precedes "reset complete"
        if channel not in (CHANNEL_CONTROL, CHANNEL_REPORTS, CHANNEL_WAKE_REPORTS):
            self._malformed(RuntimeError(f"packet on unknown channel {channel}"))
            return
        slices: list = []
        try:
            lib._separate_batch(packet, slices)
        except (RuntimeError, KeyError, IndexError) as exc:  # an unknown report id or a short batch
            self._malformed(exc)
            return
        reference = None  # 100-us ticks from the packet's receipt back to the base time, SH-2 style
        for report_id, report_bytes in slices:
            try:
                if report_id == BASE_TIMESTAMP:
                    reference = -unpack_from("<I", report_bytes, 1)[0]
                elif report_id == TIMESTAMP_REBASE:
                    reference = (reference or 0) + unpack_from("<i", report_bytes, 1)[0]
                elif report_id == self.report_id:
                    self._report(report_id, report_bytes, receipt, reference)
                elif report_id >= 0xF0:
                    self._bno._process_report(report_id, report_bytes)  # the library's bookkeeping
                    if report_id == GET_FEATURE_RESPONSE:
                        self._granted_interval_us = getattr(self._bno, "granted_interval_us", None)
                else:
                    self._counts["other_reports"] += 1
            except (RuntimeError, KeyError, IndexError, ValueError, StructError) as exc:
                self._malformed(exc)

    def _report(self, report_id: int, rb, receipt: float, reference: int | None) -> None:
        import adafruit_bno08x as lib

        (i, j, k, real), status = lib._parse_sensor_report_data(rb)
        norm2 = i * i + j * j + k * k + real * real
        if not 0.8 < norm2 < 1.2:  # Q14 unit quaternions: anything else is not a reading
            self._counts["implausible_reports"] += 1
            return
        delay_ticks = ((rb[2] >> 2) << 8) | rb[3]
        device_time = None if reference is None else receipt + (reference + delay_ticks) * TICK_S
        accuracy = unpack_from("<h", rb, 12)[0] * ACCURACY_Q12 if report_id == ROTATION_VECTOR else None
        yaw = quaternion_yaw(i, j, k, real)
        sample = Orientation(receipt_s=receipt, device_time_s=device_time, quaternion_ijkr=(i, j, k, real),
                             yaw_rad=yaw, heading_map_rad=self.heading_map_rad(yaw), accuracy_rad=accuracy,
                             status=int(status))
        now = time.monotonic()
        if self._reset_at_s is not None:
            self._reset_gaps_s.append(round(now - self._reset_at_s, 3))
            self._reset_at_s = None
        self._last_report_s = now
        self._counts["reports"] += 1
        self._last = sample
        self._pending.append(sample)

    def _device_reset(self) -> None:
        """The device reset itself (it re-advertised): its features are off; enable ours again."""
        self._counts["device_resets"] += 1
        if self._reset_at_s is None:
            self._reset_at_s = self._last_report_s
        logger.warning("%s: the BNO08x reset itself; enabling the %s report again", self.name, self.report)
        bno = self._bno
        try:
            bno._send_packet(CHANNEL_CONTROL, bno._get_feature_enable_report(self.report_id, self.interval_us))
        except PortGone as exc:
            raise DeviceError(self.name, str(exc), hint="Was the cable unplugged?") from None
        except OSError as exc:
            raise DeviceError(self.name, f"I2C transfer failed ({exc})", hint=I2C_HINT) from None

    # -- stats ---------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        uart = self._uart
        garbage = self._garbage_bytes_closed + (uart.garbage_bytes if uart is not None else 0)
        last = self._last
        out = dict(self._counts)
        out.update({
            "errors": self._counts["malformed_packets"] + self._counts["implausible_reports"],
            "garbage_bytes": garbage,
            "last_malformed": self._last_malformed,
            "report": self.report,
            "requested_interval_us": self.interval_us,
            "granted_interval_us": self._granted_interval_us,
            "reset_gaps_s": list(self._reset_gaps_s),
            "last_open_s": None if self._last_open_s is None else round(self._last_open_s, 3),
            "accuracy_status": None if last is None else last.status,
            "accuracy_rad": None if last is None else last.accuracy_rad,
        })
        return out


__all__ = ["Bno08xSource", "ShtpUart", "open_i2c_bus", "quaternion_yaw", "safe_interval_us", "wrap_angle", "REPORTS",
           "ROTATION_VECTOR", "GAME_ROTATION_VECTOR", "UART_HINT", "I2C_HINT"]
