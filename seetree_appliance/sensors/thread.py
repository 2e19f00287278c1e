"""One named thread per sensor: open with a timeout, read, hand off, reconnect with backoff.

    source = GnssSource(...)                 # anything with open(clock), read(timeout_s), close()
    thread = SensorThread(source, queue_size=64)
    thread.start()
    sample = thread.queue.get(timeout_s=0.5)  # frozen samples, oldest first
    thread.stats()                            # plain dict: rate, errors, drops, last-sample age, gaps
    thread.stop()                             # returns within about 1 s

The contract a driver (`SensorSource`) fulfils:

- `name`: the device as a user would name it ("gnss /dev/ttyACM0").
- `open(clock)`: connect, or raise `DeviceError` saying what to check. Must return or raise
  within `open_timeout_s` (drivers whose library can block forever, like the BNO08x UART
  constructor, run it in a helper thread and give up). `clock` is the monotonic clock used
  to stamp every sample at receipt.
- `read(timeout_s)`: the next sample, or None when none arrived within `timeout_s` (never
  blocks longer). Raises `DeviceError` when the device is gone (unplugged, port closed);
  the thread then closes it, records a gap and reopens with exponential backoff.
  Malformed input (garbage bytes, bad checksums) is counted by the driver in `errors` and
  skipped; it never raises.
- `close()`: release the device; safe to call twice.
- optional `stats()`: extra driver counters (e.g. bad checksums) merged into the thread's.
- optional `abort()`: make an `open` in progress give up now (called by `stop()` from another
  thread), so that a stop never waits out an open timeout.
- optional `present()`: whether the device's node is there now (a serial port's path), cheap
  enough to poll. A device that was absent when an open failed and comes back (the cable goes
  back in, udev makes the node again) is opened at once instead of after the rest of the
  backoff, which has grown to seconds by then. Without it the backoff runs its course.

The queue drops the oldest sample when full and counts the drops: a slow consumer sees the
freshest data, never a stale backlog.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from seetree_appliance.errors import DeviceError

logger = logging.getLogger("seetree.sensors")

STOP_POLL_S = 0.1  # the longest a read may block, so that stop() returns within ~1 s
HOTPLUG_POLL_S = 0.1  # how often a backoff looks whether an absent device has come back
MAX_GAPS_KEPT = 32


def port_present(port: str) -> bool | None:
    """Whether a serial port's device node exists (a `present()` for drivers on a path such as
    /dev/ttyACM0 or a /dev/serial/by-id link); None for what is not a path: a pyserial URL
    (socket://, rfc2217://) or a bare name, whose presence cannot be seen."""
    if not port or "://" in port or not os.path.isabs(port):
        return None
    return os.path.exists(port)


class SensorSource(Protocol):
    name: str

    def open(self, clock: Callable[[], float]) -> None: ...

    def read(self, timeout_s: float) -> Any | None: ...

    def close(self) -> None: ...


class SampleQueue:
    """A bounded FIFO that drops the oldest item when full, counting the drops."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"queue size must be >= 1 (got {maxsize})")
        self._items: collections.deque = collections.deque()
        self._maxsize = maxsize
        self._cond = threading.Condition()
        self.drops = 0

    def put(self, item: Any) -> None:
        with self._cond:
            if len(self._items) >= self._maxsize:
                self._items.popleft()
                self.drops += 1
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout_s: float | None = None) -> Any | None:
        """The oldest item, waiting up to `timeout_s` (None: forever); None on timeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items, timeout=timeout_s):
                return None
            return self._items.popleft()

    def drain(self) -> list:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class SensorThread:
    """Runs one `SensorSource` in its own named daemon thread."""

    def __init__(self, source: SensorSource, queue_size: int = 64, *, name: str | None = None,
                 backoff_initial_s: float = 0.2, backoff_max_s: float = 5.0,
                 rate_window_s: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.source = source
        self.queue = SampleQueue(queue_size)
        self.name = name or f"sensor:{source.name}"
        self._clock = clock
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        self._rate_window_s = rate_window_s
        self._stop = threading.Event()
        self._opened = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._state = "idle"
        self._samples = 0
        self._errors = 0
        self._opens = 0
        self._hotplugs = 0  # backoffs cut short because the device came back
        self._last_error = ""
        self._last_sample_s: float | None = None
        self._recent: collections.deque = collections.deque()
        self._gaps: collections.deque = collections.deque(maxlen=MAX_GAPS_KEPT)
        self._gap_start_s: float | None = None
        self._listeners: list[Callable[[Any], None]] = []

    # -- control ----------------------------------------------------------------------------
    def start(self) -> "SensorThread":
        if self._thread is not None:
            raise RuntimeError(f"{self.name} already started")
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 1.0) -> bool:
        """Ask the thread to stop and wait for it; True when it has. Idempotent."""
        self._stop.set()
        abort = getattr(self.source, "abort", None)
        if callable(abort) and self.alive:
            try:
                abort()
            except Exception as exc:  # aborting is best effort; the join below says whether it worked
                logger.debug("%s: abort failed: %s", self.name, exc)
        if self._thread is not None:
            self._thread.join(timeout_s)
        stopped = self._thread is None or not self._thread.is_alive()
        if not stopped:
            logger.warning("%s did not stop within %.1f s", self.name, timeout_s)
        return stopped

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait_opened(self, timeout_s: float) -> bool:
        """True once the device has been opened at least once (for start-up and tests)."""
        return self._opened.wait(timeout_s)

    def add_listener(self, callback: Callable[[Any], None]) -> None:
        """Also call `callback(sample)` from this thread for each sample (e.g. a recorder)."""
        self._listeners.append(callback)

    # -- the loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        backoff = self._backoff_initial_s
        is_open = False
        try:
            while not self._stop.is_set():
                if not is_open:
                    self._set_state("opening")
                    absent = self._present() is False  # (checked first: it may come back during the open)
                    try:
                        self.source.open(self._clock)
                    except DeviceError as exc:
                        self._error(str(exc))
                        self._set_state("reconnecting")
                        self._wait_backoff(backoff, absent)
                        backoff = min(backoff * 2.0, self._backoff_max_s)
                        continue
                    is_open = True
                    backoff = self._backoff_initial_s
                    with self._lock:
                        self._opens += 1
                    self._opened.set()
                    self._set_state("running")
                try:
                    sample = self.source.read(STOP_POLL_S)
                except DeviceError as exc:
                    self._error(str(exc))
                    self._close_quietly()
                    is_open = False
                    self._begin_gap()
                    continue
                if sample is not None:
                    self._deliver(sample)
        except Exception as exc:  # a driver bug must not die silently: record it, the supervisor sees state
            logger.exception("%s: unexpected error", self.name)
            self._error(f"unexpected {type(exc).__name__}: {exc}")
        finally:
            if is_open:
                self._close_quietly()
            self._set_state("stopped")

    def _present(self) -> bool | None:
        present = getattr(self.source, "present", None)
        if present is None:
            return None
        try:
            answer = present()
            return None if answer is None else bool(answer)
        except Exception as exc:  # a presence probe must never end the thread; without it, plain backoff
            logger.debug("%s: presence check failed: %s", self.name, exc)
            return None

    def _wait_backoff(self, backoff_s: float, was_absent: bool) -> None:
        """Wait out the backoff, or less: until stop(), or until a device that was absent when the
        open began is there (again). One that was there and failed waits it out: no hammering."""
        if not was_absent and self._present() is not False:
            self._stop.wait(backoff_s)
            return
        deadline = time.monotonic() + backoff_s
        while not self._stop.is_set():
            if self._present():
                with self._lock:
                    self._hotplugs += 1
                logger.info("%s: the device is back; opening it now", self.name)
                return
            left = deadline - time.monotonic()
            if left <= 0 or self._stop.wait(min(HOTPLUG_POLL_S, left)):
                return

    def _deliver(self, sample: Any) -> None:
        now = self._clock()
        with self._lock:
            self._samples += 1
            self._last_sample_s = now
            self._recent.append(now)
            while self._recent and now - self._recent[0] > self._rate_window_s:
                self._recent.popleft()
            if self._gap_start_s is not None:
                self._gaps.append((self._gap_start_s, now))
                logger.info("%s: back after a %.1f s gap", self.name, now - self._gap_start_s)
                self._gap_start_s = None
        self.queue.put(sample)
        for callback in self._listeners:
            callback(sample)

    def _begin_gap(self) -> None:
        with self._lock:
            if self._gap_start_s is None:
                self._gap_start_s = self._last_sample_s if self._last_sample_s is not None else self._clock()

    def _error(self, message: str) -> None:
        with self._lock:
            self._errors += 1
            repeat = message == self._last_error
            self._last_error = message
        if not repeat:  # a device that stays unplugged must not flood the log
            logger.warning("%s", message)

    def _close_quietly(self) -> None:
        try:
            self.source.close()
        except Exception as exc:  # closing a vanished device can raise anything; it is gone either way
            logger.debug("%s: close failed: %s", self.name, exc)

    def _set_state(self, state: str) -> None:
        with self._lock:
            self._state = state

    # -- reporting --------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Plain values for the display, the log and `seetree doctor`."""
        now = self._clock()
        with self._lock:
            recent = [t for t in self._recent if now - t <= self._rate_window_s]
            span = (recent[-1] - recent[0]) if len(recent) > 1 else 0.0
            out = {
                "name": self.name,
                "device": self.source.name,
                "state": self._state,
                "samples": self._samples,
                "rate_hz": round((len(recent) - 1) / span, 2) if span > 0 else 0.0,
                "errors": self._errors,
                "drops": self.queue.drops,
                "opens": self._opens,
                "hotplugs": self._hotplugs,
                "last_sample_age_s": None if self._last_sample_s is None else round(now - self._last_sample_s, 3),
                "last_error": self._last_error,
                "gaps_s": [round(b - a, 3) for a, b in self._gaps],
                "in_gap_s": None if self._gap_start_s is None else round(now - self._gap_start_s, 3),
            }
        extra = getattr(self.source, "stats", None)
        if callable(extra):
            out["driver"] = extra()
        return out
