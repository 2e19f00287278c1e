"""systemd notifications and the service watchdog (docs/systemd.md).

    notifier = SystemdNotifier()                  # a no-op when NOTIFY_SOCKET is unset
    notifier.status("waiting for sensors")        # STATUS=, only on change, rate-limited
    notifier.ready()                              # READY=1 after the first successful sensor reads
    dog = Watchdog(notifier, settings.watchdog,
                   heartbeat=lambda: owner.heartbeat_s,             # monotonic s, stamped per loop iteration
                   sensor_ages=ages_from_stats(owner.sensor_stats),  # name -> last_sample_age_s
                   checks=[lambda: None if owner.alive else "the filter owner loop died"])
    dog.start()                                   # its own thread; a no-op without WATCHDOG_USEC
    ...
    dog.stop(); notifier.stopping()               # both return within 1 s

The watchdog thread sends WATCHDOG=1 every half of WATCHDOG_USEC, and only while `healthy()`:
the filter loop's heartbeat is younger than `loop_stale_s`, every required sensor's last sample
is younger than its limit, and every extra check passes. When that stops being true it stops
pinging (and says why, once, in the log and in STATUS=); systemd then kills the process after
WatchdogSec= and `Restart=always` starts it again. A loop that hangs with the GIL held starves
this thread too, which also stops the pings: the failure mode is always "no ping".

The socket is sdnotify's (`sdnotify.SystemdNotifier`: it connects to NOTIFY_SOCKET, abstract
"@" names included). Three things are done here on top of it: the socket is made
non-blocking (a StatusHub subscriber must never block the filter loop, and a lost datagram is
followed by another one); text is sanitised before sending (sdnotify encodes Latin-1 while
systemd reads UTF-8, and a newline inside STATUS= would start a new assignment, so a message
containing "\\nWATCHDOG=1" could ping the watchdog); and WATCHDOG_USEC/WATCHDOG_PID, which
sdnotify does not read, are parsed here as sd_watchdog_enabled(3) does.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError

logger = logging.getLogger("seetree.watchdog")

SENSORS = ("camera", "gnss", "imu", "wheel")
MAX_STATUS_CHARS = 200
TICK_MAX_S = 0.25  # how often the watchdog thread re-evaluates health (and how fast it stops)

_key = tomlschema.key


# -- settings ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class WatchdogConfig:
    """[watchdog] When the service watchdog stops pinging systemd (docs/systemd.md)."""

    loop_stale_s: float = _key(3.0, unit="s", lo=0.05, hi=60.0,
                               doc="filter loop heartbeat older than this = hung: stop pinging")
    required_sensors: str = _key("camera", doc="comma-separated sensors that must be fresh for "
                                               "the pings (camera, gnss, imu, wheel); empty: none")
    camera_max_age_s: float = _key(2.0, unit="s", lo=0.05, hi=120.0,
                                   doc="newest camera frame older than this = stale (if required)")
    gnss_max_age_s: float = _key(5.0, unit="s", lo=0.05, hi=120.0,
                                 doc="newest GNSS sentence older than this = stale (if required)")
    imu_max_age_s: float = _key(1.0, unit="s", lo=0.05, hi=120.0,
                                doc="newest IMU report older than this = stale (if required)")
    wheel_max_age_s: float = _key(2.0, unit="s", lo=0.05, hi=120.0,
                                  doc="newest wheel odometry line older than this = stale (if required)")
    status_min_interval_s: float = _key(1.0, unit="s", lo=0.0, hi=60.0,
                                        doc="least time between two STATUS= updates")

    @property
    def required(self) -> dict[str, float]:
        """Required sensor -> its freshness limit (s), in the order written."""
        return {name: getattr(self, f"{name}_max_age_s") for name in _split(self.required_sensors)}

    def check(self, path: str = "<watchdog>") -> "WatchdogConfig":
        """Cross-key checks the schema cannot do; returns self. Raises ConfigError."""
        names = _split(self.required_sensors)
        for name in names:
            if name not in SENSORS:
                raise ConfigError(path, f"names an unknown sensor {name!r}{tomlschema.did_you_mean(name, SENSORS)}; "
                                  f"known: {', '.join(SENSORS)}", section="watchdog", key="required_sensors")
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ConfigError(path, f"lists {', '.join(dupes)} more than once", section="watchdog",
                              key="required_sensors")
        return self

    def check_available(self, enabled: Sequence[str], path: str = "<watchdog>") -> None:
        """A required sensor that the configuration turns off (source = "none") is an error:
        the watchdog would never ping and systemd would restart the appliance for ever."""
        missing = [n for n in self.required if n not in enabled]
        if missing:
            raise ConfigError(path, f"requires {', '.join(missing)}, which the configuration does not "
                              f"enable (enabled: {', '.join(enabled) or 'none'}); remove it from the list "
                              f"or enable the sensor", section="watchdog", key="required_sensors")


@dataclass(frozen=True)
class _WatchdogRoot:  # the one-section root tomlschema needs for a stand-alone [watchdog]
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)


_SCHEMA = tomlschema.Schema(_WatchdogRoot, {"watchdog": WatchdogConfig})


def watchdog_config_from_mapping(data: Mapping[str, Any], path: str = "<dict>") -> WatchdogConfig:
    """The [watchdog] table (its keys, not the whole document) checked and built over the
    defaults. Unknown keys, wrong types and out-of-range values are ConfigErrors naming the key;
    so are unknown or repeated sensor names. (Once [watchdog] is a section of AppConfig,
    config.py calls `cfg.watchdog.check(path)` among its cross-key checks instead.)"""
    if not isinstance(data, Mapping):
        raise ConfigError(path, f"must be a table (got {type(data).__name__})", section="watchdog")
    return _SCHEMA.from_mapping({"watchdog": data}, path).watchdog.check(path)


def _split(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


# -- the environment --------------------------------------------------------------------------
def watchdog_interval_s(environ: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """WatchdogSec= as systemd passes it (WATCHDOG_USEC, microseconds), or None when the watchdog
    is off for this process: unset, not a positive integer, or WATCHDOG_PID names another process
    (sd_watchdog_enabled(3))."""
    env = os.environ if environ is None else environ
    raw = env.get("WATCHDOG_USEC")
    if not raw:
        return None
    try:
        usec = int(raw)
    except ValueError:
        logger.warning("WATCHDOG_USEC=%r is not an integer; the watchdog is off", raw)
        return None
    if usec <= 0:
        logger.warning("WATCHDOG_USEC=%r is not positive; the watchdog is off", raw)
        return None
    raw_pid = env.get("WATCHDOG_PID")
    if raw_pid:
        try:
            target = int(raw_pid)
        except ValueError:
            logger.warning("WATCHDOG_PID=%r is not an integer; the watchdog is off", raw_pid)
            return None
        if target != (os.getpid() if pid is None else pid):
            logger.info("WATCHDOG_PID=%s is not this process (%s); the watchdog is off", target, os.getpid())
            return None
    return usec / 1e6


def sanitize(text: str) -> str:
    """One line of printable ASCII (at most MAX_STATUS_CHARS): no newline can smuggle a second
    assignment into the datagram, and systemd gets valid UTF-8 whatever sdnotify encodes."""
    out = "".join(c if " " <= c <= "~" else (" " if c in "\r\n\t" else "?") for c in text)
    out = " ".join(out.split())
    return out if len(out) <= MAX_STATUS_CHARS else out[:MAX_STATUS_CHARS - 3] + "..."


# -- notifications ----------------------------------------------------------------------------
class SystemdNotifier:
    """sd_notify(3) for this process. Every method returns whether a datagram went out; all are
    no-ops (returning False) when NOTIFY_SOCKET is unset or cannot be reached. Thread-safe."""

    def __init__(self, *, status_min_interval_s: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.address = os.environ.get("NOTIFY_SOCKET") or None
        self.status_min_interval_s = status_min_interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self._sd = None
        self._last_status: str | None = None
        self._last_status_s: float | None = None
        self._pending_status: str | None = None
        self._send_failed = False
        self.sent = 0
        self.errors = 0
        if self.address is None:
            return
        try:
            import sdnotify
        except ImportError:
            logger.error("NOTIFY_SOCKET is set but the sdnotify package is missing (pip install sdnotify): "
                         "systemd gets no READY=1 and will restart the service")
            return
        try:
            self._sd = sdnotify.SystemdNotifier(debug=True)  # debug: raise, so that we can say why
        except (OSError, TypeError, IndexError) as exc:
            logger.warning("NOTIFY_SOCKET=%s cannot be reached (%s); systemd notifications are off",
                           self.address, exc)
            self._sd = None
            return
        self._sd.socket.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sd is not None

    def notify(self, message: str) -> bool:
        """Send one datagram of "KEY=value" lines as given (callers sanitise values)."""
        if self._sd is None:
            return False
        try:
            self._sd.notify(message)
        except (OSError, UnicodeError) as exc:  # full queue (EAGAIN), systemd gone: never the caller's problem
            with self._lock:
                self.errors += 1
                first = not self._send_failed
                self._send_failed = True
            if first:
                logger.warning("systemd notification failed (%s); will keep trying", exc)
            return False
        with self._lock:
            self.sent += 1
            if self._send_failed:
                logger.info("systemd notifications work again")
            self._send_failed = False
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (with a STATUS= line in the same datagram when given)."""
        if status is None:
            return self.notify("READY=1")
        text = sanitize(status)
        if not self.notify(f"READY=1\nSTATUS={text}"):
            return False
        with self._lock:
            self._last_status, self._last_status_s, self._pending_status = text, self._clock(), None
        return True

    def status(self, text: str, *, force: bool = False) -> bool:
        """STATUS=text, only when it differs from the last one sent and at least
        `status_min_interval_s` after it (unless `force`). A text held back by the rate limit is
        kept and sent by the next call or `flush()` once the interval has passed: the latest wins."""
        text = sanitize(text)
        now = self._clock()
        with self._lock:
            if text == self._last_status:
                self._pending_status = None
                return False
            due = (self._last_status_s is None or now - self._last_status_s >= self.status_min_interval_s)
            if not (due or force):
                self._pending_status = text
                return False
        if not self.notify(f"STATUS={text}"):
            return False
        with self._lock:
            self._last_status, self._last_status_s, self._pending_status = text, now, None
        return True

    def flush(self) -> bool:
        """Send a STATUS= text the rate limit held back, if its time has come."""
        with self._lock:
            pending = self._pending_status
        return self.status(pending) if pending is not None else False

    @property
    def last_status(self) -> str | None:
        with self._lock:
            return self._last_status

    def stopping(self, status: str = "stopping") -> bool:
        """STOPPING=1: systemd then expects the process to exit (TimeoutStopSec=)."""
        return self.notify(f"STOPPING=1\nSTATUS={sanitize(status)}")

    def watchdog_ping(self) -> bool:
        return self.notify("WATCHDOG=1")

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC=: more time for a slow start-up step (e.g. building a TensorRT engine)."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={max(1, int(seconds * 1e6))}")

    def close(self) -> None:
        sd, self._sd = self._sd, None
        if sd is not None and getattr(sd, "socket", None) is not None:
            try:
                sd.socket.close()
            except OSError:
                pass


def status_subscriber(notifier: SystemdNotifier) -> Callable[[Any], None]:
    """A StatusHub subscriber: STATUS= from each snapshot's `status_line` (never blocks)."""

    def on_status(snapshot: Any) -> None:
        notifier.status(snapshot.status_line)

    return on_status


def ages_from_stats(sensor_stats: Callable[[], Mapping[str, Mapping[str, Any]]]
                    ) -> Callable[[], dict[str, float | None]]:
    """name -> last_sample_age_s, from a callable returning SensorThread.stats() per sensor name."""

    def ages() -> dict[str, float | None]:
        return {name: s.get("last_sample_age_s") for name, s in sensor_stats().items()}

    return ages


# -- the watchdog -----------------------------------------------------------------------------
class Watchdog:
    """Pings systemd from its own thread at half the watchdog interval, only while healthy."""

    def __init__(self, notifier: SystemdNotifier, settings: WatchdogConfig,
                 heartbeat: Callable[[], float | None],
                 sensor_ages: Callable[[], Mapping[str, float | None]] | None = None,
                 *, checks: Sequence[Callable[[], str | None]] = (), interval_s: float | None = None,
                 announce: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        """`heartbeat()`: the monotonic time (same clock as `clock`) of the filter loop's latest
        iteration, None before its first. `sensor_ages()`: name -> seconds since that sensor's
        newest sample (None: none yet). `checks`: more conditions, each returning why it fails
        or None. `interval_s`: the systemd watchdog interval; by default from WATCHDOG_USEC (None
        there: the watchdog is off and `start` does nothing). `announce`: also put the reason
        into STATUS= when the pings stop, so that `systemctl status` shows it."""
        settings.check()
        if settings.required and sensor_ages is None:
            raise ValueError(f"required sensors {list(settings.required)} but no sensor_ages callable")
        self.notifier = notifier
        self.settings = settings
        self.heartbeat = heartbeat
        self.sensor_ages = sensor_ages
        self.checks = tuple(checks)
        self.interval_s = watchdog_interval_s() if interval_s is None else interval_s
        self.announce = announce
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.pings = 0
        self.last_ping_s: float | None = None
        self.problem_now: str | None = None  # why it is not pinging; None while healthy
        self.stopped_pinging = 0  # how many times health was lost

    @property
    def enabled(self) -> bool:
        return self.interval_s is not None and self.notifier.enabled

    @property
    def ping_period_s(self) -> float | None:
        return None if self.interval_s is None else self.interval_s / 2.0

    # -- health --------------------------------------------------------------------------------
    def problem(self) -> str | None:
        """Why the appliance is unhealthy, or None when it is healthy."""
        now = self._clock()
        try:
            beat = self.heartbeat()
        except Exception as exc:  # a broken health source is a failed check, not a dead watchdog thread
            return f"filter loop heartbeat unreadable ({type(exc).__name__}: {exc})"
        if beat is None:
            return "filter loop has not started"
        age = now - beat
        if age > self.settings.loop_stale_s:
            return f"filter loop stalled: no iteration for {age:.1f} s (limit {self.settings.loop_stale_s:g} s)"
        required = self.settings.required
        if required:
            try:
                ages = self.sensor_ages()
            except Exception as exc:
                return f"sensor ages unreadable ({type(exc).__name__}: {exc})"
            for name, limit in required.items():
                sensor_age = ages.get(name)
                if name not in ages:
                    return f"required sensor {name} is not running"
                if sensor_age is None:
                    return f"required sensor {name} has sent nothing yet"
                if sensor_age > limit:
                    return f"required sensor {name} stale: newest sample {sensor_age:.1f} s old (limit {limit:g} s)"
        for check in self.checks:
            try:
                why = check()
            except Exception as exc:
                why = f"health check failed ({type(exc).__name__}: {exc})"
            if why:
                return str(why)
        return None

    def healthy(self) -> bool:
        return self.problem() is None

    # -- the thread ----------------------------------------------------------------------------
    def start(self) -> "Watchdog":
        """Start pinging (call after READY=1). Does nothing when the watchdog is off."""
        if self._thread is not None:
            raise RuntimeError("watchdog already started")
        if not self.enabled:
            logger.info("systemd watchdog off (%s)", "no NOTIFY_SOCKET" if not self.notifier.enabled
                        else "no WATCHDOG_USEC for this process")
            return self
        logger.info("systemd watchdog: WatchdogSec=%.3g s, ping every %.3g s while healthy",
                    self.interval_s, self.ping_period_s)
        self._thread = threading.Thread(target=self._run, name="systemd-watchdog", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 1.0) -> bool:
        """Stop the thread; True when it has (within `timeout_s`). Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self._thread is None or not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        period = self.ping_period_s
        tick = min(period, TICK_MAX_S)
        next_ping = self._clock()  # the first ping at once
        healthy = True  # as far as the log is concerned: the first problem is logged
        while not self._stop.is_set():
            try:
                why = self.problem()
            except Exception as exc:  # pragma: no cover - problem() catches its sources' errors
                why = f"health evaluation failed ({exc})"
            now = self._clock()
            if why is None:
                if not healthy:
                    logger.warning("watchdog: healthy again, pinging systemd again")
                    healthy = True
                self.problem_now = None
                if now >= next_ping:
                    if self.notifier.watchdog_ping():
                        self.pings += 1
                        self.last_ping_s = now
                    next_ping = now + period
                self.notifier.flush()
            else:
                if healthy:  # once per loss of health, not every tick
                    self.stopped_pinging += 1
                    logger.error("watchdog: not pinging systemd: %s; systemd restarts the service "
                                 "%.3g s after the last ping", why, self.interval_s)
                    if self.announce:
                        self.notifier.status(f"unhealthy: {why}", force=True)
                    healthy = False
                self.problem_now = why
            self._stop.wait(tick)
