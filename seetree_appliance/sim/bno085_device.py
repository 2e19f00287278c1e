"""A simulated BNO085 speaking SHTP over UART on a pseudo-terminal, driven by a simulated drive.

    emu = Bno085Emulator(run.imu, t0_s=30.0).start()    # emu.path: a stable symlink to the pty
    source = Bno08xSource(port=emu.path)                # the real driver, through adafruit_bno08x
    ...
    emu.inject_garbage(b"\\x00\\x7e\\x13")  # raw bytes between frames
    emu.unplug(); emu.replug()             # the pty closes; a new one behind the same path
    emu.reset()                            # the device resets itself mid-run and re-advertises
    emu.silent = True                      # it reads what the host sends and never answers
    emu.freeze_rotation()                  # reports keep coming, the rotation in them stops changing
    emu.unfreeze_rotation()
    Bno085Emulator(run.imu, rvc=True)      # PS0/PS1 set for UART-RVC: 0xAA 0xAA frames, no SHTP
    emu.stop()

    emu = Bno085Emulator(run.imu, transport="i2c").start()   # the same device on a fake I2C bus
    source = Bno08xSource(interface="i2c", i2c_bus_factory=emu.i2c_bus)

What it speaks (SHTP over UART as the BNO08x datasheet and adafruit_bno08x have it): frames
`0x7E 0x01 <SHTP packet, 0x7E/0x7D byte-stuffed> 0x7E`, an SHTP packet being a 4-byte header
(length LSB/MSB, channel, sequence number per channel) and a payload. From the host it handles:

- channel 0, command 0 (advertisement request): the SHTP advertisement (channel 0, TLVs);
- channel 1, command 1 (reset): it resets (every feature off, sequence numbers from 0) and
  announces it as after power-on: the advertisement, "reset complete" (channel 1, 0x01) and
  the unsolicited initialisation response (channel 2, 0xF1 command 0x84);
- channel 2, 0xF9 product-ID request: a 0xF8 product-ID response;
- channel 2, 0xFD Set Feature: the feature on at the requested interval (at most 400 Hz), or
  off at interval 0, echoed as a 0xFC Get Feature Response with the interval granted;
  0xFE Get Feature Request: the same response; 0xF2 command request: a 0xF1 response, status 0.

While the rotation vector (0x05) and/or game rotation vector (0x08) are on it streams, on
channel 3 at the granted interval, packets of a base timestamp reference (0xFB: 100-us ticks
from the packet's transmission back to the reference) followed by the reports: report id,
sequence number, status (accuracy status in bits 1:0, delay bits 13:8 in bits 7:2), delay
LSB, the quaternion i, j, k, real as Q14 int16 and, for 0x05, the heading accuracy estimate as
Q12 radians. When it is late (the machine stalled) it sends the overdue samples together, each
after the first behind a timestamp rebase (0xFA, cumulative, 100 us), as the hub does.

A device that never answers (wrong wiring, RVC mode, no power) is `silent=True`, from the start
or set later; clearing it makes the device answer the next reset or request (the driver's next
open). `freeze_rotation()` is a fusion that is stuck: the reports keep their rate, sequence
numbers and timestamps, but each repeats the quaternion (and accuracy) of the last report
before it, until `unfreeze_rotation()`.

The orientation: yaw from the simulated IMU (`sim.sensors.simulate_imu`, map frame), interpolated
(unwrapped) at each report's sample time, minus `heading_offset_rad` (what the driver adds back:
its yaw offset minus declination), with a small sinusoidal roll and pitch; accuracy from the
simulated estimate, status 3/2/1/0 below 3/10/30 degrees / above. Sample times follow the host
clock: simulated time = t0_s + (clock() - clock at start()). Every report sent is logged
(`log`: sim time, host sample time, raw Q14 quaternion) for tests to match against.

With `transport="i2c"` there is no pty: `i2c_bus()` gives an object with what
adafruit_bus_device's I2CDevice calls on a busio.I2C (try_lock, unlock, writeto,
readfrom_into). The host writes bare SHTP packets; a read of n bytes returns the first n bytes
of the oldest pending packet (its header first; zeros when none is pending) and consumes it
once n covers it, which is how adafruit_bno08x.i2c reads (a 4-byte header, then the whole).
Unplugged, every transfer fails with EREMOTEIO, as a bus without the device does.
"""

from __future__ import annotations

import collections
import errno
import logging
import math
import os
import queue
import select
import struct
import tempfile
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seetree_appliance.sim.sensors import ImuOrientation

logger = logging.getLogger("seetree.sim.bno085")
LOG_KEEP_REPORTS = 6000  # a minute of reports at 100 Hz

FLAG, ESCAPE = 0x7E, 0x7D
PROTOCOL_SHTP = 0x01
ROTATION_VECTOR, GAME_ROTATION_VECTOR = 0x05, 0x08
STREAMED = (ROTATION_VECTOR, GAME_ROTATION_VECTOR)
MIN_INTERVAL_US = 2500  # 400 Hz, the BNO085's fastest rotation vector
DELAY_TICKS = 3  # each report's delay field (100 us) after its reference
MAX_SAMPLES_PER_PACKET = 10
MAX_OVERDUE_SAMPLES = 40  # later than that the hub has dropped the oldest
POLL_S = 0.05
PART_NUMBER = 10004563  # the numbers a BNO085 (SH-2 3.x) reports, near enough
SW_VERSION = (3, 2, 13)
SW_BUILD = 370


def stuff(data: bytes) -> bytes:
    """SHTP-over-UART byte stuffing: 0x7E -> 0x7D 0x5E, 0x7D -> 0x7D 0x5D."""
    out = bytearray()
    for b in data:
        if b in (FLAG, ESCAPE):
            out += bytes((ESCAPE, b ^ 0x20))
        else:
            out.append(b)
    return bytes(out)


def unstuff(data: bytes) -> bytes:
    out = bytearray()
    it = iter(data)
    for b in it:
        if b == ESCAPE:
            b = next(it, 0x20) ^ 0x20
        out.append(b)
    return bytes(out)


def uart_frame(channel: int, seq: int, payload: bytes) -> bytes:
    """One SHTP packet framed for UART: flag, protocol byte, stuffed header + payload, flag."""
    header = struct.pack("<HBB", len(payload) + 4, channel, seq & 0xFF)
    return bytes((FLAG, PROTOCOL_SHTP)) + stuff(header + payload) + bytes((FLAG,))


def quaternion_from_euler(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    """(i, j, k, real) of the ZYX rotation yaw, then pitch, then roll (radians)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    real = cr * cp * cy + sr * sp * sy
    i = sr * cp * cy - cr * sp * sy
    j = cr * sp * cy + sr * cp * sy
    k = cr * cp * sy - sr * sp * cy
    return i, j, k, real


def accuracy_status(accuracy_rad: float) -> int:
    deg = math.degrees(accuracy_rad)
    return 3 if deg < 3.0 else 2 if deg < 10.0 else 1 if deg < 30.0 else 0


def _q(value: float, q_point: int) -> int:
    return int(max(-32768, min(32767, round(value * (1 << q_point)))))


@dataclass(frozen=True)
class EmittedReport:
    report_id: int
    raw_ijkr: tuple[int, int, int, int]  # Q14, as sent
    sim_t_s: float  # simulated time of the sample
    host_t_s: float  # the same instant on the emulator's clock
    yaw_map_rad: float  # the simulated map-frame yaw at sim_t_s (wrapped)
    accuracy_raw: int | None  # Q12
    status: int


class HostFrames:
    """Splits what the host writes into SHTP packets (channel, seq, payload); counts bad frames."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        self._buf += data
        out = []
        while True:
            start = self._buf.find(FLAG)
            if start < 0:
                self._buf.clear()
                return out
            end = self._buf.find(FLAG, start + 1)
            if end < 0:
                del self._buf[:start]
                return out
            body = bytes(self._buf[start + 1:end])
            if not body:  # two flags in a row: the second opens the frame
                del self._buf[:start + 1]
                continue
            del self._buf[:end + 1]
            if body[0] != PROTOCOL_SHTP or len(body) < 5:
                self.bad_frames += 1
                continue
            packet = unstuff(body[1:])
            length = struct.unpack_from("<H", packet)[0] & 0x7FFF
            if length != len(packet):
                self.bad_frames += 1
                continue
            out.append((packet[2], packet[3], packet[4:]))


class FakeI2cBus:
    """The calls adafruit_bus_device.I2CDevice makes on a busio.I2C, wired to an emulator."""

    def __init__(self, emulator: Bno085Emulator) -> None:
        self._emulator = emulator
        self._lock = threading.Lock()

    def try_lock(self) -> bool:
        return self._lock.acquire(blocking=False)

    def unlock(self) -> None:
        self._lock.release()

    def writeto(self, address: int, buffer, *, start: int = 0, end: int | None = None) -> None:
        self._emulator._i2c_write(address, bytes(buffer[start:end]))

    def readfrom_into(self, address: int, buffer, *, start: int = 0, end: int | None = None) -> None:
        end = len(buffer) if end is None else end
        buffer[start:end] = self._emulator._i2c_read(address, end - start)

    def deinit(self) -> None:
        pass


class Bno085Emulator:
    """The simulated device. Start it, point the driver at `path`, stop it at the end."""

    def __init__(self, imu: ImuOrientation, *, t0_s: float | None = None, heading_offset_rad: float = 0.0,
                 roll_amplitude_rad: float = 0.03, pitch_amplitude_rad: float = 0.02, silent: bool = False,
                 rvc: bool = False,
                 transport: str = "uart", i2c_address: int = 0x4A,
                 link_dir: str | os.PathLike | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        if transport not in ("uart", "i2c"):
            raise ValueError(f"transport must be 'uart' or 'i2c' (got {transport!r})")
        self.transport = transport
        self.i2c_address = int(i2c_address)
        self._i2c_out: deque = deque()
        self._i2c_plugged = False
        self._lock = threading.RLock()  # device state: the emulator thread and I2C callers
        self._t = np.asarray(imu.t_s, float)
        self._yaw = np.unwrap(np.asarray(imu.yaw_rad, float))
        self._acc = np.asarray(imu.accuracy_rad, float)
        self.t0_s = float(self._t[0] if t0_s is None else t0_s)
        self.heading_offset_rad = float(heading_offset_rad)
        self.roll_amplitude_rad = float(roll_amplitude_rad)
        self.pitch_amplitude_rad = float(pitch_amplitude_rad)
        self.silent = bool(silent)
        self.rvc = bool(rvc)
        self._freeze_rotation = False
        self._frozen: dict[int, tuple[tuple[int, int, int, int], int | None, int]] = {}  # report id -> (raw, acc, status)
        self._last_rotation: dict[int, tuple[tuple[int, int, int, int], int | None, int]] = {}
        self._rvc_due = 0.0
        self._rvc_index = 0
        self._clock = clock
        self._own_dir = link_dir is None and transport == "uart"
        self._dir = (Path(tempfile.mkdtemp(prefix="bno085-")) if self._own_dir else
                     Path(link_dir if link_dir is not None else tempfile.gettempdir()))
        self.path = str(self._dir / "ttyBNO085")
        # The reports sent in the last minute (tests compare them with what the driver read); bounded,
        # since the emulator runs inside the appliance for a whole simulated drive.
        self.log: collections.deque[EmittedReport] = collections.deque(maxlen=LOG_KEEP_REPORTS)
        self.last_error = ""
        self.enabled = threading.Event()  # set while a rotation vector streams
        self.counts = {"host_packets": 0, "packets_sent": 0, "reports_sent": 0, "resets": 0,
                       "dropped_packets": 0, "skipped_samples": 0, "garbage_bytes": 0, "plugs": 0}
        self._host = HostFrames()
        self._features: dict[int, int] = {}  # report id -> interval (us)
        self._due: dict[int, float] = {}  # report id -> next sample time (clock)
        self._chan_seq = [0] * 6
        self._report_seq: dict[int, int] = {}
        self._master = -1
        self._slave = -1
        self._start_clock = 0.0
        self._commands: queue.Queue = queue.Queue()
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim:bno085", daemon=True)

    # -- control (any thread) -----------------------------------------------------------------------
    def start(self) -> Bno085Emulator:
        self._start_clock = self._clock()
        with self._lock:
            self._plug()
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 1.0) -> bool:
        self._stop.set()
        self._wake()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        stopped = not self._thread.is_alive()
        if stopped:
            with self._lock:
                self._unplug()
            for fd in (self._wake_r, self._wake_w):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._wake_r = self._wake_w = -1
            if self._own_dir:
                try:
                    self._dir.rmdir()
                except OSError:
                    pass
        return stopped

    def unplug(self) -> None:
        """The cable comes out: the pty closes (the driver's port fails) and the path vanishes."""
        self._command("unplug")

    def replug(self) -> None:
        """The cable goes back in: a new pty behind the same path; the device powers up."""
        self._command("replug")

    def reset(self) -> None:
        """The device resets itself mid-run: features off; it re-advertises."""
        self._command("reset")

    def inject_garbage(self, data: bytes) -> None:
        """Write raw bytes to the line, between two frames."""
        self._command("garbage", bytes(data))

    def freeze_rotation(self) -> None:
        """Reports keep coming, each with the rotation of the last report before this call."""
        with self._lock:
            self._freeze_rotation = True

    def unfreeze_rotation(self) -> None:
        with self._lock:
            self._freeze_rotation = False
            self._frozen.clear()

    def sim_time(self, host_t_s: float) -> float:
        return self.t0_s + (host_t_s - self._start_clock)

    def yaw_map_rad(self, sim_t_s):
        """The simulated map-frame yaw at `sim_t_s` (wrapped to [-pi, pi))."""
        y = np.interp(sim_t_s, self._t, self._yaw)
        return (y + np.pi) % (2 * np.pi) - np.pi

    @property
    def plugged(self) -> bool:
        return self._master >= 0 or self._i2c_plugged

    def i2c_bus(self) -> FakeI2cBus:
        """A fresh bus object (what the driver's `i2c_bus_factory` returns) for transport="i2c"."""
        if self.transport != "i2c":
            raise RuntimeError("i2c_bus() needs Bno085Emulator(..., transport='i2c')")
        return FakeI2cBus(self)

    def _i2c_write(self, address: int, data: bytes) -> None:
        with self._lock:
            if not self._i2c_plugged or address != self.i2c_address:
                raise OSError(errno.EREMOTEIO, os.strerror(errno.EREMOTEIO))
            if not data:
                return  # the address probe
            length = struct.unpack_from("<H", data)[0] & 0x7FFF if len(data) >= 4 else 0
            if length < 4 or length > len(data):
                self._host.bad_frames += 1
                return
            self.counts["host_packets"] += 1
            if not self.silent:
                self._on_host_packet(data[2], data[4:length])

    def _i2c_read(self, address: int, n: int) -> bytes:
        with self._lock:
            if not self._i2c_plugged or address != self.i2c_address:
                raise OSError(errno.EREMOTEIO, os.strerror(errno.EREMOTEIO))
            if not self._i2c_out:
                return bytes(n)
            packet = self._i2c_out[0]
            if n >= len(packet):
                self._i2c_out.popleft()
            return packet[:n] + bytes(max(0, n - len(packet)))

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _command(self, name: str, arg=None, timeout_s: float = 2.0) -> None:
        if not self._thread.is_alive():
            raise RuntimeError("the emulator is not running (start() it first)")
        done = threading.Event()
        self._commands.put((name, arg, done))
        self._wake()
        if not done.wait(timeout_s):
            raise RuntimeError(f"the emulator did not carry out {name!r} within {timeout_s} s")

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"!")
        except OSError:
            pass

    # -- the device thread --------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as exc:  # a bug here must not silently kill the device under test
                self.counts["internal_errors"] = self.counts.get("internal_errors", 0) + 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                logger.exception("sim:bno085: unexpected error")
                self._stop.wait(POLL_S)

    def _step(self) -> None:
        """One turn: commands, what the host sent, the reports that are due."""
        with self._lock:
            self._do_commands()
        fds = [self._wake_r] + ([self._master] if self._master >= 0 else [])
        try:
            ready, _, _ = select.select(fds, [], [], self._wait_s())
        except (OSError, ValueError):
            return
        if self._wake_r in ready:
            os.read(self._wake_r, 256)
        if self._master >= 0 and self._master in ready:
            try:
                data = os.read(self._master, 4096)
            except OSError:
                data = b""
            with self._lock:
                for channel, _seq, payload in self._host.feed(data):
                    self.counts["host_packets"] += 1
                    if not (self.silent or self.rvc):
                        self._on_host_packet(channel, payload)
        with self._lock:
            self._stream()

    def _do_commands(self) -> None:
        while True:
            try:
                name, arg, done = self._commands.get_nowait()
            except queue.Empty:
                return
            if name == "unplug":
                self._unplug()
            elif name == "replug":
                if not self.plugged:
                    self._plug()
            elif name == "reset":
                self._reset(announce=True)
            elif name == "garbage":
                self.counts["garbage_bytes"] += len(arg)
                if self.transport == "uart":
                    self._write(arg)
                elif self._i2c_plugged:  # on I2C, garbage is a packet of it
                    self._i2c_out.append(arg)
            done.set()

    def _wait_s(self) -> float:
        if self.rvc and self.plugged:
            return max(0.0, min(POLL_S, self._rvc_due - self._clock()))
        if not self._due or self.silent or not self.plugged:
            return POLL_S
        return max(0.0, min(POLL_S, min(self._due.values()) - self._clock()))

    # -- the line ------------------------------------------------------------------------------------
    def _plug(self) -> None:
        if self.transport == "i2c":
            self._i2c_plugged = True
            self.counts["plugs"] += 1
            self._reset(announce=True)
            return
        master, slave = os.openpty()
        tty.setraw(slave)  # no line discipline between the bytes and the driver
        os.set_blocking(master, False)
        tmp = self._dir / f".ttyBNO085.{os.getpid()}.{self.counts['plugs']}"
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)  # re-pointed in one step: the driver reopens the same name
        self._master, self._slave = master, slave
        self.counts["plugs"] += 1
        self._host = HostFrames()
        self._reset(announce=True)  # power-on

    def _unplug(self) -> None:
        self._i2c_plugged = False
        self._i2c_out.clear()
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1
        self._features.clear()
        self._due.clear()
        self.enabled.clear()
        if self.transport == "uart":
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass

    def _write(self, data: bytes) -> bool:
        """The whole of `data`, or (the host not reading, the buffer full) nothing at all."""
        if self._master < 0:
            return False
        view = memoryview(data)
        sent = 0
        deadline = self._clock() + 0.1
        while sent < len(view):
            try:
                sent += os.write(self._master, view[sent:])
            except BlockingIOError:
                if sent == 0:  # the host is not reading: this packet is lost whole
                    self.counts["dropped_packets"] += 1
                    return False
                if self._clock() > deadline:
                    return False
                select.select([], [self._master], [], 0.01)
            except OSError:
                return False
        return True

    def _send(self, channel: int, payload: bytes) -> bool:
        """One SHTP packet to the host (framed on UART, queued on I2C); False when it was lost."""
        if self.silent or not self.plugged:
            return False
        seq = self._chan_seq[channel]
        self._chan_seq[channel] = (seq + 1) & 0xFF
        if self.transport == "i2c":
            if len(self._i2c_out) >= 256:  # nobody reads: the hub's queue overflows
                self._i2c_out.popleft()
                self.counts["dropped_packets"] += 1
            self._i2c_out.append(struct.pack("<HBB", len(payload) + 4, channel, seq) + payload)
            sent = True
        else:
            sent = self._write(uart_frame(channel, seq, payload))
        if sent:
            self.counts["packets_sent"] += 1
        return sent

    # -- SH-2 ---------------------------------------------------------------------------------------
    def _reset(self, announce: bool) -> None:
        self._features.clear()
        self._due.clear()
        self.enabled.clear()
        self._chan_seq = [0] * 6
        self._report_seq = {}
        self.counts["resets"] += 1
        if announce:
            self._send(0, self._advertisement())
            self._send(1, bytes((0x01,)))  # reset complete
            init = bytearray(16)
            init[0], init[2] = 0xF1, 0x84  # command response: initialise (unsolicited), status 0
            self._send(2, bytes(init))

    @staticmethod
    def _advertisement() -> bytes:
        def tlv(tag: int, value: bytes) -> bytes:
            return bytes((tag, len(value))) + value

        return (b"\x00" + tlv(0x80, b"1.0.1\x00") + tlv(1, struct.pack("<I", 0)) + tlv(2, struct.pack("<H", 256))
                + tlv(3, struct.pack("<H", 256)) + tlv(4, struct.pack("<H", 256)) + tlv(5, struct.pack("<H", 256))
                + tlv(8, b"SHTP\x00") + tlv(6, b"\x00") + tlv(9, b"command\x00")
                + tlv(8, b"executable\x00") + tlv(6, b"\x01") + tlv(9, b"device\x00")
                + tlv(8, b"sensorhub\x00") + tlv(6, b"\x02") + tlv(9, b"control\x00")
                + tlv(6, b"\x03") + tlv(9, b"inputNormal\x00") + tlv(6, b"\x04") + tlv(9, b"inputWake\x00")
                + tlv(6, b"\x05") + tlv(9, b"inputGyroRv\x00"))

    def _on_host_packet(self, channel: int, payload: bytes) -> None:
        if not payload:
            return
        if channel == 0 and payload[0] == 0x00:
            self._send(0, self._advertisement())
        elif channel == 1 and payload[0] == 0x01:
            self._reset(announce=True)
        elif channel == 2:
            rid = payload[0]
            if rid == 0xF9:  # product-ID request
                major, minor, patch = SW_VERSION
                self._send(2, struct.pack("<BBBBIIHH", 0xF8, 0, major, minor, PART_NUMBER, SW_BUILD, patch, 0))
            elif rid == 0xFD and len(payload) >= 17:  # Set Feature
                _, feature, flags, sens, interval, batch, specific = struct.unpack_from("<BBBHIII", payload)
                granted = 0 if interval == 0 else max(MIN_INTERVAL_US, interval)
                if feature in STREAMED:
                    if granted:
                        if self._features.get(feature) != granted:
                            self._due[feature] = self._clock() + granted * 1e-6
                        self._features[feature] = granted
                        self.enabled.set()
                    else:
                        self._features.pop(feature, None)
                        self._due.pop(feature, None)
                        if not self._features:
                            self.enabled.clear()
                self._send(2, struct.pack("<BBBHIII", 0xFC, feature, flags, sens, granted, batch, specific))
            elif rid == 0xFE and len(payload) >= 2:  # Get Feature Request
                feature = payload[1]
                self._send(2, struct.pack("<BBBHIII", 0xFC, feature, 0, 0, self._features.get(feature, 0), 0, 0))
            elif rid == 0xF2 and len(payload) >= 3:  # command request: done, status 0
                resp = bytearray(16)
                resp[0], resp[1], resp[2] = 0xF1, payload[1], payload[2]
                self._send(2, bytes(resp))

    def _stream(self) -> None:
        if self.rvc and self.plugged and self._clock() >= self._rvc_due:
            self._send_rvc()
            return
        if self.silent or not self.plugged or not self._due:
            return
        now = self._clock()
        samples = []
        for feature, due in list(self._due.items()):
            interval = self._features[feature] * 1e-6
            overdue = int((now - due) // interval) + 1 if now >= due else 0
            if overdue > MAX_OVERDUE_SAMPLES:
                self.counts["skipped_samples"] += overdue - MAX_OVERDUE_SAMPLES
                due += (overdue - MAX_OVERDUE_SAMPLES) * interval
            while due <= now:
                samples.append((due, feature))
                due += interval
            self._due[feature] = due
        samples.sort()
        for k in range(0, len(samples), MAX_SAMPLES_PER_PACKET):
            self._send_samples(samples[k:k + MAX_SAMPLES_PER_PACKET])

    def _send_rvc(self) -> None:
        """One UART-RVC frame (what the sensor sends with PS0/PS1 selecting RVC): 0xAA 0xAA, index,
        yaw/pitch/roll in 0.01 degree, x/y/z acceleration in mg, 3 reserved bytes, checksum."""
        now = self._clock()
        self._rvc_due = max(self._rvc_due + 0.01, now)
        yaw = float(self.yaw_map_rad(self.sim_time(now))) - self.heading_offset_rad
        yaw_cdeg = round(math.degrees((yaw + math.pi) % (2 * math.pi) - math.pi) * 100)
        body = struct.pack("<Bhhhhhh", self._rvc_index & 0xFF, max(-18000, min(17999, yaw_cdeg)),
                           0, 0, 0, 0, 1000) + bytes(3)
        self._rvc_index += 1
        self._write(b"\xaa\xaa" + body + bytes((sum(body) & 0xFF,)))

    def _send_samples(self, samples: list[tuple[float, int]]) -> None:
        body = bytearray()
        records = []
        previous = None
        for host_t, feature in samples:
            if previous is not None:
                body += struct.pack("<Bi", 0xFA, round((host_t - previous) * 1e4))
            previous = host_t
            report, record = self._report(feature, host_t)
            body += report
            records.append(record)
        first = samples[0][0]
        base = round((self._clock() - first) * 1e4) + DELAY_TICKS
        payload = struct.pack("<BI", 0xFB, max(0, base)) + bytes(body)
        if self._send(3, payload):
            self.counts["reports_sent"] += len(records)
            self.log.extend(records)

    def _report(self, feature: int, host_t: float) -> tuple[bytes, EmittedReport]:
        sim_t = self.sim_time(host_t)
        yaw_map = float(self.yaw_map_rad(sim_t))
        yaw = yaw_map - self.heading_offset_rad
        roll = self.roll_amplitude_rad * math.sin(2 * math.pi * 0.5 * sim_t)
        pitch = self.pitch_amplitude_rad * math.sin(2 * math.pi * 0.3 * sim_t + 1.0)
        q = quaternion_from_euler(yaw, pitch, roll)
        raw = tuple(_q(c, 14) for c in q)
        accuracy = float(np.interp(sim_t, self._t, self._acc))
        status = accuracy_status(accuracy)
        acc_raw = _q(accuracy, 12) if feature == ROTATION_VECTOR else None
        if self._freeze_rotation:  # a stuck fusion: the last rotation before the freeze, again and again
            last = self._last_rotation.get(feature, (raw, acc_raw, status))
            raw, acc_raw, status = self._frozen.setdefault(feature, last)
        self._last_rotation[feature] = (raw, acc_raw, status)
        seq = self._report_seq.get(feature, 0)
        self._report_seq[feature] = (seq + 1) & 0xFF
        status_byte = ((DELAY_TICKS >> 8) << 2) | status
        report = struct.pack("<BBBBhhhh", feature, seq, status_byte, DELAY_TICKS & 0xFF, *raw)
        if acc_raw is not None:
            report += struct.pack("<h", acc_raw)
        return report, EmittedReport(feature, raw, sim_t, host_t, yaw_map, acc_raw, status)

    def stats(self) -> dict:
        out = dict(self.counts)
        out["host_bad_frames"] = self._host.bad_frames
        out["features"] = dict(self._features)
        return out


__all__ = ["Bno085Emulator", "EmittedReport", "FakeI2cBus", "HostFrames", "quaternion_from_euler", "stuff", "unstuff",
           "uart_frame", "accuracy_status"]
