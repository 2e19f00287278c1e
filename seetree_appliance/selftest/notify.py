"""A stand-in for systemd's notification socket: the fault suite's process scenarios and the
tests of anything that calls sd_notify listen on it.

    with NotifySocket() as ns:
        env = ns.child_env(watchdog_usec=400_000)                 # NOTIFY_SOCKET, WATCHDOG_USEC
        proc = subprocess.Popen([...], env=env)
        ns.wait_for("READY", "1", timeout_s=20)                   # a NotifyMessage, or AssertionError
        pings = ns.wait_count("WATCHDOG", "1", 3, timeout_s=5)
        ...make the loop hang...
        ns.assert_silent("WATCHDOG", "1", for_s=1.0, after=t)

(tests/notify_harness.py wraps it in the `notify_socket` pytest fixture.)

It binds an AF_UNIX datagram socket (as systemd does, with SO_PASSCRED so that each message
carries the sender's pid) in a short temporary directory, and a reader thread stamps every
datagram with `time.monotonic()` on arrival. Waits are on a condition variable with timeouts:
no test sleeps to synchronise. Each datagram is parsed into its KEY=value lines
(sd_notify(3)); `messages` keeps them all, in order.
"""

from __future__ import annotations

import os
import shutil
import socket
import struct
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

SOCKET_NAME = "notify.sock"


@dataclass(frozen=True)
class NotifyMessage:
    t: float  # time.monotonic() when it arrived
    raw: str
    fields: dict[str, str] = field(default_factory=dict)
    pid: int | None = None  # the sender, from SCM_CREDENTIALS

    def get(self, key: str) -> str | None:
        return self.fields.get(key)

    def has(self, key: str, value: str | None = None) -> bool:
        return key in self.fields and (value is None or self.fields[key] == value)


def parse_datagram(data: bytes) -> dict[str, str]:
    """KEY=value lines as systemd reads them (UTF-8; lines without '=' are ignored)."""
    out: dict[str, str] = {}
    for line in data.decode("utf-8", errors="replace").split("\n"):
        if "=" in line:
            key, value = line.split("=", 1)
            out[key] = value
    return out


class NotifySocket:
    """The listening end. `close()` (the fixture does it) stops the reader and removes the socket."""

    def __init__(self, directory: str | None = None) -> None:
        # sun_path holds 108 bytes: pytest's tmp_path can be longer, so use a short /tmp dir.
        self._dir = tempfile.mkdtemp(prefix="sdn-", dir=directory or "/tmp")
        self.path = os.path.join(self._dir, SOCKET_NAME)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.settimeout(0.1)
        self.messages: list[NotifyMessage] = []
        self._cond = threading.Condition()
        self._closed = threading.Event()
        self._reader = threading.Thread(target=self._read, name="notify-socket", daemon=True)
        self._reader.start()

    # -- the environment a child needs ----------------------------------------------------------
    def child_env(self, watchdog_usec: int | None = None, watchdog_pid: int | None = None,
                  base: dict[str, str] | None = None, **extra: str) -> dict[str, str]:
        """A copy of `base` (default os.environ) with NOTIFY_SOCKET and, if given, WATCHDOG_USEC
        and WATCHDOG_PID set (both removed otherwise, so the test's own environment cannot leak)."""
        env = dict(os.environ if base is None else base)
        env["NOTIFY_SOCKET"] = self.path
        env.pop("WATCHDOG_USEC", None)
        env.pop("WATCHDOG_PID", None)
        if watchdog_usec is not None:
            env["WATCHDOG_USEC"] = str(int(watchdog_usec))
        if watchdog_pid is not None:
            env["WATCHDOG_PID"] = str(int(watchdog_pid))
        env.update(extra)
        return env

    # -- receiving ------------------------------------------------------------------------------
    def _read(self) -> None:
        cred_size = socket.CMSG_SPACE(struct.calcsize("3i"))
        while not self._closed.is_set():
            try:
                data, ancdata, _flags, _addr = self.sock.recvmsg(65536, cred_size)
            except TimeoutError:
                continue
            except OSError:
                return
            t = time.monotonic()
            pid = None
            for level, kind, payload in ancdata:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = struct.unpack("3i", payload[:struct.calcsize("3i")])[0]
            msg = NotifyMessage(t, data.decode("utf-8", errors="replace"), parse_datagram(data), pid)
            with self._cond:
                self.messages.append(msg)
                self._cond.notify_all()

    def snapshot(self) -> list[NotifyMessage]:
        with self._cond:
            return list(self.messages)

    def matching(self, key: str, value: str | None = None, *, after: float | None = None,
                 where: Callable[[NotifyMessage], bool] | None = None) -> list[NotifyMessage]:
        """Messages so far with `key` (= `value` when given), arrived after `after`."""
        return [m for m in self.snapshot()
                if m.has(key, value) and (after is None or m.t > after) and (where is None or where(m))]

    def wait_count(self, key: str, value: str | None, count: int, timeout_s: float, *,
                   after: float | None = None,
                   where: Callable[[NotifyMessage], bool] | None = None) -> list[NotifyMessage]:
        """Wait until `count` matching messages have arrived; the first `count` of them.
        AssertionError (listing what did arrive) on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                found = [m for m in self.messages
                         if m.has(key, value) and (after is None or m.t > after) and (where is None or where(m))]
                if len(found) >= count:
                    return found[:count]
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
        want = f"{key}={value}" if value is not None else key
        raise AssertionError(f"waited {timeout_s:g} s for {count} x {want!r}, got {len(found)}; "
                             f"all messages: {self.describe()}")

    def wait_for(self, key: str, value: str | None = None, timeout_s: float = 10.0, *,
                 after: float | None = None,
                 where: Callable[[NotifyMessage], bool] | None = None) -> NotifyMessage:
        """The first matching message (arrived after `after`), waiting up to `timeout_s`."""
        return self.wait_count(key, value, 1, timeout_s, after=after, where=where)[0]

    def assert_silent(self, key: str, value: str | None = None, *, for_s: float,
                      after: float | None = None) -> None:
        """No matching message arrives after `after` (default: now) within the next `for_s`
        seconds. This observes an absence over a window; it is not a sleep for synchronisation."""
        start = time.monotonic() if after is None else after
        deadline = time.monotonic() + for_s
        with self._cond:
            while True:
                bad = [m for m in self.messages if m.has(key, value) and m.t > start]
                if bad:
                    raise AssertionError(f"{key}={value} arrived {bad[0].t - start:.3f} s after the start "
                                         f"of the silent window; all messages: {self.describe()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self._cond.wait(left)

    def describe(self, limit: int = 40) -> str:
        msgs = self.snapshot()
        if not msgs:
            return "(none)"
        t0 = msgs[0].t
        shown = [f"+{m.t - t0:.3f}s {m.raw!r}" for m in msgs[-limit:]]
        return ("... " if len(msgs) > limit else "") + "; ".join(shown)

    @staticmethod
    def intervals(msgs: list[NotifyMessage]) -> list[float]:
        return [b.t - a.t for a, b in zip(msgs, msgs[1:])]

    def close(self) -> None:
        self._closed.set()
        self._reader.join(1.0)
        self.sock.close()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "NotifySocket":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["NotifyMessage", "NotifySocket", "parse_datagram"]
