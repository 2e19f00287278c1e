"""A simulated u-blox ZED-F9P on a pseudo-terminal: NMEA out, UBX configuration in.

    with SimulatedZedF9P(run) as dev:                 # run: a SimRun (sim/run.py)
        source = GnssNmeaSource(dev.path)             # the driver opens the pty like any port
        ...
        dev.unplug(); dev.replug()                    # close and reopen the pty, same dev.path
        dev.inject_garbage(b"\\x00\\xff junk\\r\\n")  # raw bytes on the line
        dev.corrupt_next_checksum()                   # the next sentence gets a wrong checksum
        dev.freeze(); dev.unfreeze()                  # the same position, epoch after epoch
        dev.jump(20.0, 0.0); dev.jump(0.0, 0.0)       # every position 20 m off (map frame), then back
        dev.drift(0.2, heading_rad); dev.drift(0.0)   # walking away at 0.2 m/s, then snapping back
        dev.received                                  # every UBX frame the host sent, decoded

Output. One epoch every CFG_RATE_MEAS x CFG_RATE_NAV ms of run time (default the simulator's
[gnss] rate_hz, 10 Hz), paced by `clock` (real time at `speed` = 1). The epoch at run time T
reports the latest simulated fix with t_s <= T (`run.gnss`: the uncorrected-GNSS error model
of sim/config.py GnssConfig, already converted from the map's metric frame to WGS84 by the
map frame). Sentences, in the receiver's order: RMC, VTG, GGA, GLL, GST, ZDA, each at its
CFG_MSGOUT_NMEA_ID_*_<interface> rate (default GGA, RMC, VTG, GST every epoch; talker GN).
Latitude/longitude carry 7 decimals of minutes (CFG_NMEA_HIGHPREC on, as `seetree flash
gnss` sets it; 5 decimals when a host turns it off). Speed and course are the receiver's
simulated (Doppler) velocity, `run.gnss.velocity_xy_mps` (speed over ground; course clockwise
from true north, with the map grid's convergence removed numerically). Altitude, satellites
and HDOP are constants. Without a run the device reports "no fix" epochs forever (quality 0,
RMC status V), like a receiver indoors.

Input. UBX frames written by the host are decoded with pyubx2 (UBXReader.parse, checksum
checked). CFG-VALSET is applied to the layers it names (RAM: at once, e.g. a new measurement
rate; BBR, Flash: stored) and answered ACK-ACK; so are the legacy CFG-RATE, CFG-MSG and
CFG-CFG. Anything else, a frame with a bad checksum, an unknown key, or a key listed in
`nak_keys`, is answered ACK-NAK and nothing of it is applied. (A real receiver ignores a
frame with a bad checksum and answers polls; the NAK makes the host's failure visible.)
`respond=False` makes the device silent, for timeout tests. Transactions in CFG-VALSET are
not modelled: each message is applied on receipt.

Position faults (for the fault suite; the time, fix quality, satellites and HDOP stay as they
were, as a receiver that is wrong without knowing it reports them): `freeze()` repeats the
position, speed and course of the last epoch before it in every epoch until `unfreeze()`;
`jump(dx_m, dy_m)` offsets every position by that many metres in the map frame (grid x, y)
until `jump(0, 0)`; `drift(rate_mps, direction_rad)` adds an offset that grows at `rate_mps`
along `direction_rad` (map frame, counter-clockwise from grid x) from the next epoch on, until
`drift(0)`, after which the positions are right again at once (a receiver that re-converges).
Offsets go through the map frame (`run.world.frame`): map metres, then WGS84. `sent[i].fault`
names what an epoch carried.

The pty. The master side belongs to the simulator (one thread does all its I/O, so an ACK
never lands inside a sentence); the slave side is set raw and held open by the simulator
too, so the line survives the host closing and reopening it. A new pty gets a new
/dev/pts/N, so `path` is a symlink in a temporary directory, re-pointed on `replug()`; while
unplugged it does not exist, as /dev/ttyACM0 vanishes when the USB cable is pulled.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime as _dt
import math
import os
import select
import shutil
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from seetree_appliance.odometry.increments import speed_course_from_velocity
from seetree_appliance.sensors.ubx_config import UBX_ERRORS

SENT_KEEP_EPOCHS = 600  # a minute of epochs at 10 Hz

NMEA_IDS = {"GGA": 0x00, "GLL": 0x01, "GSA": 0x02, "GSV": 0x03, "RMC": 0x04, "VTG": 0x05, "GRS": 0x06,
            "GST": 0x07, "ZDA": 0x08, "GBS": 0x09, "DTM": 0x0A, "GNS": 0x0D, "VLW": 0x0F}
OUTPUT_ORDER = ("RMC", "VTG", "GGA", "GLL", "GST", "ZDA")  # the sentences this simulator writes
DEFAULT_OUTPUT = {"RMC": 1, "VTG": 1, "GGA": 1, "GST": 1}
DEFAULT_START_UTC = _dt.datetime(2026, 6, 15, 10, 0, 0, tzinfo=_dt.timezone.utc)
MIN_MEAS_MS = 25
MAX_UBX_PAYLOAD = 4096


# -- NMEA formatting ------------------------------------------------------------------------
def nmea_checksum(body: str) -> int:
    cs = 0
    for ch in body.encode("ascii"):
        cs ^= ch
    return cs


def nmea_sentence(body: str, *, corrupt: bool = False) -> bytes:
    """'$' + body + '*HH\\r\\n'; `corrupt` writes a wrong checksum."""
    cs = nmea_checksum(body) ^ (0x5A if corrupt else 0)
    return f"${body}*{cs:02X}\r\n".encode("ascii")


def format_angle(value_deg: float | None, degree_digits: int, hemispheres: str, decimals: int = 7) -> tuple[str, str]:
    """(d..dmm.mmmmmmm, hemisphere) rounded in integer units of the last minute decimal (exact)."""
    if value_deg is None or not math.isfinite(value_deg):
        return "", ""
    unit = 10 ** decimals
    total = round(abs(value_deg) * 60.0 * unit)
    deg, rem = divmod(total, 60 * unit)
    minutes, frac = divmod(rem, unit)
    text = f"{deg:0{degree_digits}d}{minutes:02d}" + (f".{frac:0{decimals}d}" if decimals else "")
    return text, hemispheres[0] if value_deg >= 0 else hemispheres[1]


def _hhmmss(t: _dt.datetime) -> str:
    return f"{t.hour:02d}{t.minute:02d}{t.second:02d}.{t.microsecond // 10000:02d}"


@dataclass(frozen=True)
class SimEpoch:
    """What the simulated receiver reports for one epoch (the truth the tests compare with)."""

    run_t_ms: int             # run time of the epoch (ms from the run's start)
    fix_index: int            # index into run.gnss (-1: no fix)
    utc: _dt.datetime
    lat_deg: float | None
    lon_deg: float | None
    fix_quality: int
    satellites: int
    hdop: float | None
    altitude_m: float | None
    speed_mps: float | None
    course_deg: float | None
    lat_sd_m: float | None
    lon_sd_m: float | None

    @property
    def device_time_s(self) -> float:
        u = self.utc
        return u.hour * 3600.0 + u.minute * 60.0 + u.second + u.microsecond / 1e6


def epoch_sentences(e: SimEpoch, talker: str = "GN", kinds: Iterable[str] = OUTPUT_ORDER,
                    minute_decimals: int = 7) -> dict[str, str]:
    """The NMEA bodies (no '$', no checksum) of one epoch, by sentence type."""
    hms = _hhmmss(e.utc)
    lat, ns = format_angle(e.lat_deg, 2, "NS", minute_decimals)
    lon, ew = format_angle(e.lon_deg, 3, "EW", minute_decimals)
    valid = e.fix_quality > 0 and bool(lat)
    mode = {0: "N", 1: "A", 2: "D", 4: "R", 5: "F", 6: "E"}.get(e.fix_quality, "A") if valid else "N"
    kn = "" if e.speed_mps is None else f"{e.speed_mps * 3600.0 / 1852.0:.3f}"
    kmh = "" if e.speed_mps is None else f"{e.speed_mps * 3.6:.3f}"
    cog = "" if e.course_deg is None else f"{e.course_deg:.2f}"
    hdop = "99.99" if e.hdop is None else f"{e.hdop:.2f}"
    alt = "" if e.altitude_m is None or not valid else f"{e.altitude_m:.3f}"
    sep = "-19.500" if valid else ""
    out = {}
    for k in kinds:
        if k == "GGA":
            out[k] = (f"{talker}GGA,{hms},{lat},{ns},{lon},{ew},{e.fix_quality if valid else 0},"
                      f"{e.satellites:02d},{hdop},{alt},{'M' if alt else ''},{sep},{'M' if sep else ''},,")
        elif k == "RMC":
            out[k] = (f"{talker}RMC,{hms},{'A' if valid else 'V'},{lat},{ns},{lon},{ew},{kn if valid else ''},"
                      f"{cog if valid else ''},{e.utc:%d%m%y},,,{mode},V")
        elif k == "VTG":
            out[k] = (f"{talker}VTG,{cog if valid else ''},T,,M,{kn if valid else ''},N,{kmh if valid else ''},K,"
                      f"{mode}")
        elif k == "GLL":
            out[k] = f"{talker}GLL,{lat},{ns},{lon},{ew},{hms},{'A' if valid else 'V'},{mode}"
        elif k == "GST":
            sd_lat = "" if e.lat_sd_m is None else f"{e.lat_sd_m:.3f}"
            sd_lon = "" if e.lon_sd_m is None else f"{e.lon_sd_m:.3f}"
            major = max(e.lat_sd_m or 0.0, e.lon_sd_m or 0.0)
            minor = min(e.lat_sd_m or 0.0, e.lon_sd_m or 0.0)
            out[k] = (f"{talker}GST,{hms},{major:.1f},{major:.3f},{minor:.3f},0.0,{sd_lat},{sd_lon},"
                      f"{2.0 * major:.3f}")
        elif k == "ZDA":
            out[k] = f"{talker}ZDA,{hms},{e.utc:%d},{e.utc:%m},{e.utc:%Y},00,00"
    return out


def epochs_from_run(run, *, start_s: float = 0.0, end_s: float | None = None, altitude_m: float = 250.0,
                    start_utc: _dt.datetime = DEFAULT_START_UTC) -> tuple[np.ndarray, list[SimEpoch]]:
    """(fix times in integer ms, one SimEpoch per simulated fix within [start_s, end_s]).

    run.gnss holds the fixes (map-frame metres and their WGS84 lon/lat through the map frame)
    and the receiver's velocity (map frame); its direction (CCW from grid east) becomes a course
    (clockwise from true north) by measuring the grid azimuth of true north at each fix.
    """
    g, frame, cfg = run.gnss, run.world.frame, run.config.gnss
    keep = (g.t_s >= start_s - 1e-9) & ((g.t_s <= end_s + 1e-9) if end_s is not None else True)
    idx = np.flatnonzero(keep)
    t = g.t_s[idx]
    vel = g.velocity_xy_mps[idx]
    lon, lat = g.lon_deg[idx], g.lat_deg[idx]
    x0, y0 = frame.to_xy(lon, lat)
    x1, y1 = frame.to_xy(lon, lat + 1e-5)
    # true north's azimuth clockwise from grid north, measured at each fix: minus the convergence
    north_grid_az_rad = np.arctan2(np.asarray(x1) - x0, np.asarray(y1) - y0)
    speed, course = speed_course_from_velocity(vel[:, 0], vel[:, 1], -north_grid_az_rad)
    sd = math.hypot(cfg.offset_sd_m, cfg.noise_sd_m)
    t_ms = np.round(t * 1000.0).astype(np.int64)
    epochs = [SimEpoch(int(t_ms[i]), int(idx[i]), start_utc + _dt.timedelta(milliseconds=int(t_ms[i])),
                       float(lat[i]), float(lon[i]), int(g.fix_quality[idx[i]]), int(g.satellites[idx[i]]),
                       float(g.hdop[idx[i]]), altitude_m, float(speed[i]), float(course[i]),
                       sd, sd)
              for i in range(idx.size)]
    return t_ms, epochs


# -- what the device received ----------------------------------------------------------------
@dataclass(frozen=True)
class ReceivedUbx:
    raw: bytes
    identity: str             # pyubx2's name, e.g. "CFG-VALSET"; "?" when undecodable
    parsed: Any               # the pyubx2 UBXMessage, or None
    reply: str | None         # "ACK", "NAK" or None (silent)
    error: str = ""
    config: Mapping[str, Any] = field(default_factory=dict)  # CFG-VALSET key -> value


@dataclass(frozen=True)
class SentEpoch:
    epoch: SimEpoch           # as reported (position faults applied)
    sentences: tuple[str, ...]
    corrupted: tuple[str, ...]
    plugged: bool             # False: the epoch fell into an unplugged interval
    fault: str = ""           # "", or "frozen", "offset" (a jump or a drift): what the position carried


class SimulatedZedF9P:
    """See the module docstring. Start with `start()` or a `with` block; `path` is the port."""

    def __init__(self, run=None, *, start_s: float = 0.0, end_s: float | None = None, rate_hz: float | None = None,
                 speed: float = 1.0, talker: str = "GN", interface: str = "USB",
                 output: Mapping[str, int] | None = None, high_precision: bool = True,
                 start_utc: _dt.datetime = DEFAULT_START_UTC, altitude_m: float = 250.0,
                 clock: Callable[[], float] = time.monotonic, nak_keys: Iterable[str] = (),
                 respond: bool = True, link_dir: str | None = None, baud: int = 115200) -> None:
        if speed <= 0:
            raise ValueError("speed must be > 0")
        self.run = run
        self.speed = float(speed)
        self.talker = talker
        self.interface = interface.upper()
        self.baud = baud
        self.clock = clock
        self.nak_keys = frozenset(nak_keys)
        self.respond = respond
        self.start_utc = start_utc
        self._altitude_m = altitude_m
        if run is not None:
            self._fix_ms, self._epochs = epochs_from_run(run, start_s=start_s, end_s=end_s, altitude_m=altitude_m,
                                                        start_utc=start_utc)
            if not self._epochs:
                raise ValueError(f"the run has no GNSS fixes between {start_s} s and {end_s} s")
            self._first_ms, self._last_ms = int(self._fix_ms[0]), int(self._fix_ms[-1])
            rate = rate_hz if rate_hz is not None else run.config.gnss.rate_hz
        else:
            self._fix_ms, self._epochs = np.zeros(0, np.int64), []
            self._first_ms, self._last_ms = 0, None
            rate = rate_hz if rate_hz is not None else 10.0
        # running configuration (the RAM layer as it acts) and the stored layers
        self.meas_period_ms = int(round(1000.0 / rate))
        self.nav_rate = 1
        self.high_precision = bool(high_precision)
        self.msg_rates: dict[str, int] = dict(DEFAULT_OUTPUT if output is None else output)
        self.layers: dict[str, dict[str, Any]] = {"RAM": {}, "BBR": {}, "Flash": {}}
        # what happened
        self.received: list[ReceivedUbx] = []
        # the epochs of the last minute (bounded: the device runs for a whole drive); sent_count: all
        self.sent: collections.deque[SentEpoch] = collections.deque(maxlen=SENT_KEEP_EPOCHS)
        self.sent_count = 0
        self.ignored_bytes = 0
        self.dropped_bytes = 0
        self.finished = threading.Event()  # the run's last epoch has been written
        self._cond = threading.Condition()
        self._corrupt: list[str | None] = []
        # position faults (see the module docstring), read by the device thread under _cond
        self._freeze_wanted = False
        self._frozen: SimEpoch | None = None
        self._last_reported: SimEpoch | None = None
        self._jump_m = (0.0, 0.0)
        self._drift: tuple[float, float, int | None] | None = None  # (rate m/s, direction rad, start run ms)
        self._requests: list[tuple[Callable[[], Any], threading.Event, list]] = []
        self._req_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._own_dir = link_dir is None
        self.link_dir = link_dir or tempfile.mkdtemp(prefix="seetree-gnss-")
        self.path = os.path.join(self.link_dir, "ttyGNSS")
        self._master: int | None = None
        self._slave: int | None = None
        self.slave_name: str | None = None
        self._wake_r, self._wake_w = os.pipe()
        self._rx = b""
        self._epoch_count = 0
        self.unplugs = 0

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> "SimulatedZedF9P":
        if self._thread is not None:
            raise RuntimeError("already started")
        self._plug()
        self._thread = threading.Thread(target=self._loop, name="sim-zed-f9p", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(2.0)
        self._unplug()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1
        if self._own_dir:
            shutil.rmtree(self.link_dir, ignore_errors=True)

    def __enter__(self) -> "SimulatedZedF9P":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- test controls (run in the device thread, so they never cut a sentence) ----------------
    def unplug(self, timeout_s: float = 2.0) -> None:
        """Close the pty (the host's reads fail) and remove `path`."""
        self._call(self._unplug_counted, timeout_s)

    def replug(self, timeout_s: float = 2.0) -> None:
        """A new pty behind the same `path`."""
        self._call(self._plug, timeout_s)

    def inject_garbage(self, data: bytes, timeout_s: float = 2.0) -> None:
        """Write raw bytes between two sentences."""
        self._call(lambda: self._write(bytes(data)), timeout_s)

    def corrupt_next_checksum(self, kind: str | None = None) -> None:
        """The next sentence (of type `kind`, e.g. "GGA", when given) gets a wrong checksum."""
        with self._cond:
            self._corrupt.append(kind)

    def freeze(self) -> None:
        """Report the last epoch's position, speed and course in every epoch until `unfreeze()`."""
        with self._cond:
            self._freeze_wanted = True

    def unfreeze(self) -> None:
        with self._cond:
            self._freeze_wanted = False
            self._frozen = None

    def jump(self, dx_m: float, dy_m: float) -> None:
        """Every position from the next epoch on is off by (dx_m, dy_m) in the map frame; (0, 0) ends it."""
        self._need_frame()
        with self._cond:
            self._jump_m = (float(dx_m), float(dy_m))

    def drift(self, rate_mps: float, direction_rad: float = 0.0) -> None:
        """From the next epoch on the position walks away at `rate_mps` along `direction_rad` (map
        frame); `drift(0)` ends it and the positions are right again."""
        self._need_frame()
        with self._cond:
            self._drift = (float(rate_mps), float(direction_rad), None) if rate_mps else None

    def _need_frame(self) -> None:
        if self.run is None:
            raise RuntimeError("position faults need a simulated run (the map frame converts the offsets)")

    def _faulted(self, epoch: SimEpoch) -> tuple[SimEpoch, str]:
        """The epoch as the faulty receiver reports it (device thread)."""
        with self._cond:
            if self._freeze_wanted and self._frozen is None:
                self._frozen = self._last_reported or epoch
            frozen = self._frozen
            dx, dy = self._jump_m
            if self._drift is not None:
                rate, direction, start = self._drift
                if start is None:
                    start = epoch.run_t_ms
                    self._drift = (rate, direction, start)
                walked = rate * (epoch.run_t_ms - start) / 1000.0
                dx, dy = dx + walked * math.cos(direction), dy + walked * math.sin(direction)
        fault = ""
        if frozen is not None:
            epoch = dataclasses.replace(epoch, lat_deg=frozen.lat_deg, lon_deg=frozen.lon_deg,
                                        altitude_m=frozen.altitude_m, speed_mps=frozen.speed_mps,
                                        course_deg=frozen.course_deg)
            fault = "frozen"
        elif (dx or dy) and epoch.lat_deg is not None and epoch.lon_deg is not None:
            frame = self.run.world.frame
            x, y = frame.to_xy(epoch.lon_deg, epoch.lat_deg)
            lon, lat = frame.to_lonlat(float(x) + dx, float(y) + dy)
            epoch = dataclasses.replace(epoch, lat_deg=float(lat), lon_deg=float(lon))
            fault = "offset"
        with self._cond:
            self._last_reported = epoch
        return epoch, fault

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def wait_epochs(self, n: int, timeout_s: float) -> bool:
        """True once `n` epochs have been written (counting those lost while unplugged)."""
        with self._cond:
            return self._cond.wait_for(lambda: self.sent_count >= n, timeout=timeout_s)

    def wait_received(self, n: int, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.received) >= n, timeout=timeout_s)

    @property
    def epochs(self) -> list[SimEpoch]:
        """Every epoch the run would produce at the simulator's fix rate (the simulated fixes)."""
        return list(self._epochs)

    # -- internals: pty -----------------------------------------------------------------------
    def _plug(self) -> None:
        if self._master is not None:
            return
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no CR/LF translation, before anyone opens it
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_name = os.ttyname(slave)
        tmp = self.path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(self.slave_name, tmp)
        os.replace(tmp, self.path)
        self._rx = b""

    def _unplug_counted(self) -> None:
        if self._master is not None:
            self.unplugs += 1
        self._unplug()

    def _unplug(self) -> None:
        if os.path.lexists(self.path):
            try:
                os.unlink(self.path)
            except OSError:
                pass
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def _call(self, fn: Callable[[], Any], timeout_s: float) -> Any:
        if self._thread is None or not self._thread.is_alive():
            return fn()
        done, box = threading.Event(), []
        with self._req_lock:
            self._requests.append((fn, done, box))
        self._wake()
        if not done.wait(timeout_s):
            raise TimeoutError("the simulated receiver did not answer the request")
        if box and isinstance(box[0], BaseException):
            raise box[0]
        return box[0] if box else None

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _write(self, data: bytes) -> bool:
        if self._master is None:
            return False
        try:
            n = os.write(self._master, data)
        except BlockingIOError:  # nobody reads and the line buffer is full: the bytes are lost
            n = 0
        except OSError:
            n = 0
        if n < len(data):
            self.dropped_bytes += len(data) - n
        return n == len(data)

    # -- internals: the device loop -------------------------------------------------------------
    def _loop(self) -> None:
        run_ms = self._first_ms
        t0 = self.clock()
        while not self._stop.is_set():
            self._serve_requests()
            period = self.meas_period_ms * max(1, self.nav_rate)
            due = t0 + (run_ms - self._first_ms) / 1000.0 / self.speed
            done = self._last_ms is not None and run_ms > self._last_ms
            wait = 0.2 if done else max(0.0, min(0.2, due - self.clock()))
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            try:
                ready, _, _ = select.select(fds, [], [], wait)
            except (OSError, ValueError):  # a descriptor closed under us: go round again
                continue
            if self._wake_r in ready:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
            if self._master is not None and self._master in ready:
                self._read_master()
            if not done and self.clock() >= due:
                self._write_epoch(run_ms)
                run_ms += period
                if self._last_ms is not None and run_ms > self._last_ms:
                    self.finished.set()

    def _serve_requests(self) -> None:
        with self._req_lock:
            requests, self._requests = self._requests, []
        for fn, done, box in requests:
            try:
                box.append(fn())
            except Exception as exc:  # noqa: BLE001 - handed back to the caller, who raises it
                box.append(exc)
            done.set()

    def _epoch_at(self, run_ms: int) -> SimEpoch:
        if not self._epochs:
            return SimEpoch(run_ms, -1, self.start_utc + _dt.timedelta(milliseconds=run_ms), None, None, 0, 0,
                            None, None, None, None, None, None)
        i = int(np.searchsorted(self._fix_ms, run_ms, side="right")) - 1
        e = self._epochs[max(i, 0)]
        if e.run_t_ms == run_ms:
            return e
        return SimEpoch(run_ms, e.fix_index, self.start_utc + _dt.timedelta(milliseconds=run_ms), e.lat_deg,
                        e.lon_deg, e.fix_quality, e.satellites, e.hdop, e.altitude_m, e.speed_mps, e.course_deg,
                        e.lat_sd_m, e.lon_sd_m)

    def _write_epoch(self, run_ms: int) -> None:
        epoch, fault = self._faulted(self._epoch_at(run_ms))
        n = self._epoch_count
        self._epoch_count += 1
        kinds = [k for k in OUTPUT_ORDER if self.msg_rates.get(k, 0) > 0 and n % self.msg_rates[k] == 0]
        bodies = epoch_sentences(epoch, self.talker, kinds, 7 if self.high_precision else 5)
        plugged = self._master is not None
        corrupted = []
        for k in kinds:
            with self._cond:
                hit = next((i for i, want in enumerate(self._corrupt) if want in (None, k)), None)
                if hit is not None:
                    self._corrupt.pop(hit)
            if hit is not None:
                corrupted.append(k)
            self._write(nmea_sentence(bodies[k], corrupt=hit is not None))
        with self._cond:
            self.sent.append(SentEpoch(epoch, tuple(kinds), tuple(corrupted), plugged, fault))
            self.sent_count += 1
            self._cond.notify_all()

    def _read_master(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: the host side hung up; our own slave fd keeps the line, so rare
            return
        self._rx += data
        self._parse_ubx()

    def _parse_ubx(self) -> None:
        buf = self._rx
        while True:
            i = buf.find(b"\xb5\x62")
            if i < 0:
                keep = 1 if buf.endswith(b"\xb5") else 0
                self.ignored_bytes += len(buf) - keep
                buf = buf[len(buf) - keep:]
                break
            if i:
                self.ignored_bytes += i
                buf = buf[i:]
            if len(buf) < 6:
                break
            length = int.from_bytes(buf[4:6], "little")
            if length > MAX_UBX_PAYLOAD:
                self._record(buf[:6], "?", None, "NAK", f"implausible payload length {length}", buf[2], buf[3])
                buf = buf[2:]
                continue
            if len(buf) < 8 + length:
                break
            frame, buf = buf[:8 + length], buf[8 + length:]
            self._handle_frame(frame)
        self._rx = buf

    def _handle_frame(self, frame: bytes) -> None:
        from pyubx2 import SET, VALCKSUM, UBXReader

        cls_id, msg_id = frame[2], frame[3]
        try:
            parsed = UBXReader.parse(frame, msgmode=SET, validate=VALCKSUM)
        except UBX_ERRORS as exc:
            self._record(frame, "?", None, "NAK", f"{type(exc).__name__}: {exc}", cls_id, msg_id)
            return
        identity = getattr(parsed, "identity", "?")
        handler = {"CFG-VALSET": self._cfg_valset, "CFG-RATE": self._cfg_rate, "CFG-MSG": self._cfg_msg,
                   "CFG-CFG": self._cfg_cfg}.get(identity)
        if handler is None:
            self._record(frame, identity, parsed, "NAK", "not supported by the simulated receiver", cls_id, msg_id)
            return
        try:
            config, error = handler(parsed)
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            config, error = {}, f"{type(exc).__name__}: {exc}"
        self._record(frame, identity, parsed, "NAK" if error else "ACK", error, cls_id, msg_id, config)

    def _record(self, raw, identity, parsed, reply, error, cls_id, msg_id, config=None) -> None:
        from pyubx2 import GET, UBXMessage

        sent_reply = reply if self.respond else None
        if sent_reply is not None:
            ack = UBXMessage("ACK", "ACK-ACK" if reply == "ACK" else "ACK-NAK", GET, clsID=cls_id, msgID=msg_id)
            self._write(ack.serialize())
        with self._cond:
            self.received.append(ReceivedUbx(bytes(raw), identity, parsed, sent_reply, error, dict(config or {})))
            self._cond.notify_all()

    # CFG handlers return (decoded config, error); an error means NAK and nothing applied.
    def _cfg_valset(self, msg) -> tuple[dict, str]:
        items = {k: v for k, v in vars(msg).items() if k.startswith("CFG_")}
        layers = [name for bit, name in ((1, "RAM"), (2, "BBR"), (4, "Flash")) if getattr(msg, name.lower(), 0)]
        if not layers:
            return items, "no layer selected"
        if not items:
            return items, "no configuration keys"
        unknown = [k for k in items if k.startswith("CFG_0x")]
        if unknown:
            return items, f"unknown key(s) {', '.join(unknown)}"
        refused = sorted(set(items) & self.nak_keys)
        if refused:
            return items, f"key(s) refused by this receiver: {', '.join(refused)}"
        meas = items.get("CFG_RATE_MEAS")
        if meas is not None and not MIN_MEAS_MS <= int(meas) <= 65535:
            return items, f"CFG_RATE_MEAS {meas} ms out of range"
        if items.get("CFG_RATE_NAV") is not None and not 1 <= int(items["CFG_RATE_NAV"]) <= 127:
            return items, "CFG_RATE_NAV out of range"
        for name in layers:
            self.layers[name].update(items)
        if "RAM" in layers:
            self._apply(items)
        return items, ""

    def _apply(self, items: Mapping[str, Any]) -> None:
        suffix = f"_{self.interface}"
        for key, value in items.items():
            if key == "CFG_RATE_MEAS":
                self.meas_period_ms = int(value)
            elif key == "CFG_RATE_NAV":
                self.nav_rate = int(value)
            elif key == "CFG_NMEA_HIGHPREC":
                self.high_precision = bool(value)
            elif key.startswith("CFG_MSGOUT_NMEA_ID_") and key.endswith(suffix):
                self.msg_rates[key[len("CFG_MSGOUT_NMEA_ID_"):-len(suffix)]] = int(value)

    def _cfg_rate(self, msg) -> tuple[dict, str]:
        items = {"CFG_RATE_MEAS": int(msg.measRate), "CFG_RATE_NAV": int(msg.navRate)}
        if not MIN_MEAS_MS <= items["CFG_RATE_MEAS"] <= 65535 or items["CFG_RATE_NAV"] < 1:
            return items, "rate out of range"
        self.layers["RAM"].update(items)
        self._apply(items)
        return items, ""

    def _cfg_msg(self, msg) -> tuple[dict, str]:
        if int(msg.msgClass) != 0xF0:
            return {}, f"message class 0x{int(msg.msgClass):02x} is not simulated"
        names = {v: k for k, v in NMEA_IDS.items()}
        name = names.get(int(msg.msgID))
        if name is None:
            return {}, f"NMEA message id 0x{int(msg.msgID):02x} unknown"
        field_name = {"USB": "rateUSB", "UART1": "rateUART1", "UART2": "rateUART2", "I2C": "rateDDC",
                      "SPI": "rateSPI"}[self.interface]
        rate = getattr(msg, field_name, None)
        if rate is None:
            rate = getattr(msg, "rate", 0)  # the 3-byte form sets the port it arrives on
        items = {f"CFG_MSGOUT_NMEA_ID_{name}_{self.interface}": int(rate)}
        self.layers["RAM"].update(items)
        self._apply(items)
        return items, ""

    def _cfg_cfg(self, msg) -> tuple[dict, str]:
        save = bytes(getattr(msg, "saveMask", b"\x00"))
        if any(save):
            if getattr(msg, "devBBR", 0):
                self.layers["BBR"].update(self.layers["RAM"])
            if getattr(msg, "devFlash", 0):
                self.layers["Flash"].update(self.layers["RAM"])
        return {}, ""
