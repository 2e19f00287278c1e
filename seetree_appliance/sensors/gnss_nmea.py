"""GNSS driver: NMEA 0183 (GGA, RMC, VTG, GST) from a serial port, one `GnssFix` per epoch.

    source = GnssNmeaSource("/dev/seetree-gnss", baud=115200)
    thread = SensorThread(source).start()       # sensors/thread.py: reconnects with backoff
    fix = thread.queue.get(timeout_s=1.0)       # GnssFix (sensors/samples.py)

Sentences are parsed by pynmea2 with the checksum required (`check=True`); any talker ID is
accepted (GN, GP, GL, GA, GB...). Bytes before a '$' on a line, lines without one, binary
(UBX) frames and over-long lines are counted as garbage and skipped; a sentence whose
checksum is wrong or missing is counted in `bad_checksums`; one that pynmea2 cannot parse,
or an epoch with a field that does not convert (e.g. a latitude of "12x"; the whole epoch is
dropped), in `unparsable`. None of these ever raises. A vanished port (unplugged USB, closed pty: pyserial's SerialException or an
OSError) raises `DeviceError`, and the `SensorThread` closes, records the gap and reopens.

The fix-merging rule (`EpochMerger`). An epoch is the set of sentences with one UTC time
(hhmmss.ss of GGA, RMC and GST; VTG carries no time and joins the epoch being collected, or
waits for the next timed sentence when none is). A fix is emitted, whichever comes first:

1. complete: as soon as the epoch holds every sentence type seen in the two previous epochs
   (the receiver's set is learned, so with GGA+RMC+VTG+GST enabled the fix leaves with the
   last of them and adds no latency; one lost sentence does not shrink the set, a message
   turned off leaves it after two epochs);
2. next epoch: when a sentence with a different UTC time (or a second VTG) arrives;
3. idle: when the line has been silent for `idle_flush_s` (default 0.05 s; a receiver sends an
   epoch's sentences in one burst, so this only matters for the first epoch after a start and
   when the receiver stops sending a type).

The set is not learned from the first epoch after the port opens (it may have been cut).
A sentence that arrives for an epoch already emitted is counted in `late_sentences` (it is
not merged: fixes are immutable) and its type is added to the learned set, so the next epoch
waits for it. An epoch without GGA or RMC (no position, no time) is dropped and counted.
Position comes from GGA (quality > 0), else from RMC when its status is A; speed and course
from RMC, else VTG. `receipt_s` is the clock reading when the epoch's first byte was read.

Precision: pynmea2 converts ddmm.mmmmm to degrees as float(dd) + float(mm.mmmmm) / 60, so
the resolution is the receiver's: standard u-blox NMEA gives 5 decimals of minutes
(1.7e-7 deg, ~2 cm); high-precision NMEA (CFG_NMEA_HIGHPREC, set by `seetree flash gnss`)
gives 7 (1.7e-9 deg).
"""

from __future__ import annotations

import collections
import datetime as _dt
import errno as _errno
import logging
import time
from collections.abc import Callable
from typing import Any

import pynmea2

from seetree_appliance.errors import DeviceError
from seetree_appliance.sensors.samples import GnssFix
from seetree_appliance.sensors.thread import port_present

logger = logging.getLogger("seetree.sensors")

KNOTS_TO_MPS = 1852.0 / 3600.0
MAX_LINE_BYTES = 256  # NMEA allows 82 characters; u-blox high-precision sentences stay under 120
PORT_TIMEOUT_S = 0.02  # the longest one serial read blocks; read(timeout_s) never exceeds timeout_s
MERGED_TYPES = ("GGA", "RMC", "VTG", "GST")
RMC_MODE_QUALITY = {"A": 1, "D": 2, "R": 4, "F": 5, "E": 6, "N": 0}

PORT_HINT = ("Check the receiver's USB cable and that the port exists (`ls -l {port}`; the ZED-F9P enumerates "
             "as /dev/ttyACM*, and a udev rule such as SUBSYSTEM==\"tty\", ATTRS{{idVendor}}==\"1546\", "
             "SYMLINK+=\"seetree-gnss\" gives it the stable name /dev/seetree-gnss), and that this user may "
             "open it (member of the dialout group: `sudo usermod -aG dialout $USER`, then log in again).")


def seconds_of_day(t: _dt.time | None) -> float | None:
    if t is None:
        return None
    if not isinstance(t, _dt.time):  # pynmea2 hands back the raw text when a field does not convert
        raise ValueError(f"not a time: {t!r}")
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond / 1e6


def _float(value: Any) -> float | None:
    if value is None or value == "":
        return None
    return float(value)


class EpochMerger:
    """NMEA lines in, one `GnssFix` per epoch out (the rule is in the module docstring).

    Pure logic, no I/O: `feed(line, receipt_s)` returns the fixes completed by that line
    (0, 1 or 2), `poll_idle(now)` the fix that idled out, if any. Never raises on input.
    """

    def __init__(self, idle_flush_s: float = 0.05) -> None:
        self.idle_flush_s = idle_flush_s
        self.counts: collections.Counter = collections.Counter()
        self._history: collections.deque[frozenset[str]] = collections.deque(maxlen=2)
        self._last_emitted_time: float | None = None
        self._last_input_mono: float | None = None
        self._epochs_seen = 0
        self._reset()

    def _reset(self) -> None:
        self._msgs: dict[str, Any] = {}
        self._time: float | None = None
        self._receipt_s: float | None = None

    # -- input ------------------------------------------------------------------------------
    def feed(self, line: bytes | str, receipt_s: float, now_mono: float | None = None) -> list[GnssFix]:
        """Process one line (with or without CR/LF). Returns the fixes it completed."""
        now_mono = time.monotonic() if now_mono is None else now_mono
        self._last_input_mono = now_mono
        msg = self._parse(line)
        if msg is None:
            return []
        kind = msg.sentence_type
        self.counts[f"sentences_{kind}"] += 1
        if kind not in MERGED_TYPES:
            self.counts["ignored_sentences"] += 1
            return []
        try:
            t = seconds_of_day(getattr(msg, "timestamp", None)) if kind != "VTG" else None
        except (ValueError, TypeError, AttributeError):
            self.counts["unparsable"] += 1
            return []
        out: list[GnssFix] = []
        if t is not None and self._time is None and t == self._last_emitted_time:
            self.counts["late_sentences"] += 1  # belongs to an epoch already handed off
            if self._history:
                self._history[-1] = self._history[-1] | {kind}
            return out
        if self._msgs and ((t is not None and self._time is not None and t != self._time) or kind in self._msgs):
            self._emit(out)
        if not self._msgs:
            self._receipt_s = receipt_s
        self._msgs[kind] = msg
        if t is not None and self._time is None:
            self._time = t
        expected = self.expected_types
        if expected and self._time is not None and expected <= self._msgs.keys():
            self._emit(out)
        return out

    def touch(self, now_mono: float) -> None:
        """Bytes arrived (perhaps not yet a whole line): the line is not idle."""
        self._last_input_mono = now_mono

    def poll_idle(self, now_mono: float) -> GnssFix | None:
        """The pending epoch when the line has been silent for `idle_flush_s` (rule 3)."""
        if (self._msgs and self._last_input_mono is not None
                and now_mono - self._last_input_mono >= self.idle_flush_s):
            out: list[GnssFix] = []
            self._emit(out)
            return out[0] if out else None
        return None

    def _parse(self, line: bytes | str):
        raw = line.encode("utf-8", "replace") if isinstance(line, str) else bytes(line)
        raw = raw.strip(b"\r\n\x00 ")
        if not raw:
            return None
        start = raw.rfind(b"$")
        if start < 0:
            self.counts["garbage_lines"] += 1
            return None
        if start > 0:
            self.counts["garbage_prefixes"] += 1  # junk, or a truncated sentence, before the '$'
            raw = raw[start:]
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            self.counts["garbage_lines"] += 1
            return None
        try:
            msg = pynmea2.parse(text, check=True)
        except pynmea2.ChecksumError:
            self.counts["bad_checksums"] += 1
            return None
        except (pynmea2.ParseError, ValueError, TypeError, AttributeError, KeyError, IndexError):
            self.counts["unparsable"] += 1
            return None
        if not isinstance(msg, pynmea2.TalkerSentence):  # proprietary ($PUBX) or query sentences
            self.counts["ignored_sentences"] += 1
            return None
        return msg

    # -- output -----------------------------------------------------------------------------
    @property
    def expected_types(self) -> frozenset[str]:
        """The sentence types an epoch is complete with (learned; empty until two epochs passed)."""
        return frozenset().union(*self._history)

    def _emit(self, out: list[GnssFix]) -> None:
        msgs, t, receipt = self._msgs, self._time, self._receipt_s
        if self._epochs_seen > 0:  # the first epoch may have been cut by the port opening
            self._history.append(frozenset(msgs))
        self._epochs_seen += 1
        self._reset()
        if "GGA" not in msgs and "RMC" not in msgs:
            self.counts["epochs_without_position"] += 1
            return
        try:
            fix = self._build(msgs, t, receipt)
        except (ValueError, TypeError, AttributeError, IndexError, OverflowError):
            self.counts["unparsable"] += 1
            return
        self._last_emitted_time = t
        self.counts["fixes"] += 1
        out.append(fix)

    @staticmethod
    def _build(msgs: dict[str, Any], t: float | None, receipt_s: float | None) -> GnssFix:
        gga, rmc, vtg, gst = (msgs.get(k) for k in MERGED_TYPES)
        lat = lon = alt = hdop = None
        quality, sats = 0, 0
        if gga is not None:
            quality = int(gga.gps_qual) if gga.gps_qual not in (None, "") else 0
            sats = int(gga.num_sats) if gga.num_sats not in (None, "") else 0
            hdop = _float(gga.horizontal_dil)
            if quality > 0 and gga.lat and gga.lon:
                lat, lon = float(gga.latitude), float(gga.longitude)
                alt = _float(gga.altitude)
        date = None
        speed = course = None
        if rmc is not None:
            valid = rmc.status == "A"
            if gga is None:
                mode = (getattr(rmc, "mode_indicator", None) or "A") if valid else "N"
                quality = RMC_MODE_QUALITY.get(mode, 1 if valid else 0)
            if lat is None and valid and rmc.lat and rmc.lon:
                lat, lon = float(rmc.latitude), float(rmc.longitude)
            if rmc.spd_over_grnd is not None:
                speed = float(rmc.spd_over_grnd) * KNOTS_TO_MPS
            course = _float(rmc.true_course)
            if rmc.datestamp is not None:
                date = rmc.datestamp.isoformat()
        if vtg is not None:
            if speed is None:
                if vtg.spd_over_grnd_kmph is not None:
                    speed = float(vtg.spd_over_grnd_kmph) / 3.6
                elif vtg.spd_over_grnd_kts is not None:
                    speed = float(vtg.spd_over_grnd_kts) * KNOTS_TO_MPS
            if course is None:
                course = _float(vtg.true_track)
        lat_sd = lon_sd = None
        if gst is not None:
            lat_sd, lon_sd = _float(gst.std_dev_latitude), _float(gst.std_dev_longitude)
        return GnssFix(receipt_s=float(receipt_s if receipt_s is not None else 0.0), device_time_s=t,
                       lat_deg=lat, lon_deg=lon, altitude_m=alt, fix_quality=quality, satellites=sats,
                       hdop=hdop, speed_mps=speed, course_deg=course, lat_sd_m=lat_sd, lon_sd_m=lon_sd,
                       date_utc=date)


class GnssNmeaSource:
    """A `SensorSource` (sensors/thread.py) reading NMEA from a serial port with pyserial."""

    def __init__(self, port: str, baud: int = 115200, *, idle_flush_s: float = 0.05,
                 exclusive: bool = True) -> None:
        self.port = port
        self.baud = int(baud)
        self.name = f"gnss {port}"
        self.exclusive = exclusive
        self._idle_flush_s = idle_flush_s
        self._ser = None
        self._clock: Callable[[], float] = time.monotonic
        self._merger = EpochMerger(idle_flush_s)
        self._ready: collections.deque[GnssFix] = collections.deque()
        self._buf = b""
        self._buf_stamp = 0.0
        self._bytes = 0
        self._garbage_bytes = 0
        self._overlong = 0
        self._opens = 0
        self._lines = 0

    # -- SensorSource -------------------------------------------------------------------------
    def present(self) -> bool | None:
        """Whether the port's device node is there (the sensor thread's hotplug check)."""
        return port_present(self.port)

    def open(self, clock: Callable[[], float]) -> None:
        import serial  # pyserial

        self._clock = clock
        self.close()
        try:
            self._ser = serial.Serial(self.port, self.baud, timeout=PORT_TIMEOUT_S, exclusive=self.exclusive)
        except (serial.SerialException, OSError, ValueError) as exc:
            problem, hint = describe_open_error(exc, self.port, self.baud)
            raise DeviceError(self.name, problem, hint=hint) from None
        self._opens += 1
        self._buf = b""
        # A new connection starts a new epoch: nothing half-collected before the gap survives.
        self._merger = _carry_counts(self._merger, EpochMerger(self._idle_flush_s))
        self._ready.clear()

    def read(self, timeout_s: float) -> GnssFix | None:
        if self._ready:
            return self._ready.popleft()
        ser = self._ser
        if ser is None:
            raise DeviceError(self.name, "port is not open")
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            now = time.monotonic()
            remaining = deadline - now
            try:
                waiting = ser.in_waiting
                if waiting:
                    data = ser.read(waiting)
                elif remaining >= PORT_TIMEOUT_S:
                    data = ser.read(1)  # blocks at most PORT_TIMEOUT_S
                    if data:
                        more = ser.in_waiting
                        if more:
                            data += ser.read(more)
                else:
                    data = b""
            except (OSError, TypeError, AttributeError) as exc:  # SerialException is an OSError
                raise DeviceError(self.name, f"read failed ({exc})",
                                  hint="The receiver was unplugged or lost power; reconnecting.") from None
            if data:
                self._take(data, self._clock(), time.monotonic())
            else:
                idle = self._merger.poll_idle(time.monotonic())
                if idle is not None:
                    self._ready.append(idle)
            if self._ready:
                return self._ready.popleft()
            if not data and deadline - time.monotonic() < PORT_TIMEOUT_S:
                return None  # too little time left for another blocking read: never overrun

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (OSError, TypeError, AttributeError) as exc:  # a vanished port; it is gone either way
                logger.debug("%s: close failed: %s", self.name, exc)

    def stats(self) -> dict[str, Any]:
        c = self._merger.counts
        garbage = c["garbage_lines"] + c["garbage_prefixes"] + self._overlong
        return {
            "port": self.port, "baud": self.baud, "opens": self._opens, "bytes": self._bytes, "lines": self._lines,
            "fixes": c["fixes"], "bad_checksums": c["bad_checksums"], "unparsable": c["unparsable"],
            "garbage": garbage, "garbage_lines": c["garbage_lines"], "garbage_prefixes": c["garbage_prefixes"],
            "overlong_lines": self._overlong, "ignored_sentences": c["ignored_sentences"],
            "late_sentences": c["late_sentences"], "epochs_without_position": c["epochs_without_position"],
            "errors": c["bad_checksums"] + c["unparsable"] + garbage,
            "sentences": {k[len("sentences_"):]: v for k, v in sorted(c.items()) if k.startswith("sentences_")},
        }

    # -- internals ----------------------------------------------------------------------------
    def _take(self, data: bytes, stamp: float, now_mono: float) -> None:
        """Split bytes into lines; each line is stamped with the read that brought its first byte."""
        self._bytes += len(data)
        self._merger.touch(now_mono)
        buf = self._buf + data
        first_stamp = self._buf_stamp if self._buf else stamp
        *lines, rest = buf.split(b"\n")
        for i, line in enumerate(lines):
            self._lines += 1
            if len(line) > MAX_LINE_BYTES:
                self._overlong += 1
                line = line[-MAX_LINE_BYTES:]  # a sentence may still end the line
            self._ready.extend(self._merger.feed(line, first_stamp if i == 0 else stamp, now_mono))
        if len(rest) > MAX_LINE_BYTES:  # no newline in sight: binary data or a stuck line
            self._overlong += 1
            rest = rest[-MAX_LINE_BYTES:]
        if not lines:
            stamp = first_stamp
        self._buf, self._buf_stamp = rest, stamp


def describe_open_error(exc: Exception, port: str, baud: int) -> tuple[str, str]:
    """(problem, what to check) for a serial port that would not open."""
    code, text = getattr(exc, "errno", None), str(exc)
    if "exclusively lock" in text:
        return ("port is in use by another program",
                "Stop the other program (the seetree service, or `seetree flash gnss`) and try again.")
    if code == _errno.ENOENT or "No such file" in text:
        problem = "port not found"
    elif code in (_errno.EACCES, _errno.EPERM) or "Permission denied" in text:
        problem = "permission denied opening the port"
    else:
        problem = f"cannot open the port at {baud} baud ({text})"
    return problem, PORT_HINT.format(port=port)


def _carry_counts(old: EpochMerger, new: EpochMerger) -> EpochMerger:
    new.counts = old.counts
    return new
