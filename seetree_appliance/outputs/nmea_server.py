"""NMEA 0183 of the estimated pose over TCP (and optionally a serial port), for gpsd and autosteer.

    server = NmeaServer(hub, NmeaSettings(port=10110)).start()
    ...                                   # gpsd -n tcp://localhost:10110
    server.stop()                         # idempotent; also `with NmeaServer(...) as server:`

Behaviour (docs/outputs.md, "NMEA server"):

- One I/O thread owns every socket (a `selectors` loop, all sockets non-blocking). The hub
  callback only stores the snapshot and writes one byte to a wake-up socket: publishing never
  waits for a client.
- Rate. Each new snapshot is sent as soon as it arrives, at most `max_rate_hz` (faster
  snapshots are coalesced: the newest wins). When the filter publishes slower than
  `min_rate_hz` (default 10 Hz), the latest snapshot is repeated so that sentences leave at
  least every 1/min_rate_hz: a repeat is that snapshot dead-reckoned at its speed and heading
  to the moment of sending (`nmea.dead_reckon`). Once the newest snapshot is older than
  `stale_after_s`, repeats are "no fix" sentences (quality 0, RMC status V): a stopped filter
  never looks like a live position. Nothing is sent before the first snapshot.
- Time. A sentence's UTC time is the snapshot's `utc_s` plus the time since that `utc_s`
  value was first seen (the filter may publish several snapshots on one GNSS/camera time),
  and always at least 0.01 s after the previous one: gpsd 3.22 reads a GGA whose time repeats
  the previous GGA's as a lost fix ("latch mode").
- Clients. At most `max_clients`; one more is accepted and closed at once (counted in
  `rejected`). Each client has a bounded output buffer (`client_buffer_bytes`): a client
  whose buffer would overflow, or that has taken no byte for `client_stall_s` while data
  waits, is dropped; the others are not delayed. Bytes a client sends are read and discarded.
- Serial (`serial_port` non-empty): a writer thread with a one-snapshot slot (the newest
  payload replaces one not yet written), pyserial with a write timeout; a port that fails is
  closed and reopened every `serial_retry_s`. A serial port never delays the TCP clients.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import math
import selectors
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError
from seetree_appliance.outputs import check_fields, listen_socket, settings_from_mapping
from seetree_appliance.outputs.nmea import SENTENCE_TYPES, check_talker, dead_reckon, encode, sentences
from seetree_appliance.runtime.status import ApplianceStatus, StatusHub

logger = logging.getLogger("seetree.outputs")

SECTION = "nmea_output"
_key = tomlschema.key
RECV_BYTES = 4096


@dataclass(frozen=True)
class NmeaSettings:
    """[nmea_output] NMEA 0183 of the estimated pose over TCP and, optionally, a serial port."""

    enabled: bool = _key(True, doc="serve NMEA at all")
    host: str = _key("0.0.0.0", doc="TCP address to listen on (0.0.0.0: every interface, 127.0.0.1: this machine)")
    port: int = _key(10110, lo=0, hi=65535, doc="TCP port (10110 is NMEA-0183's; 0 picks a free one)")
    talker: str = _key("GP", doc="talker ID of every sentence: two capital letters (gpsd takes GP or GN)")
    sentences: str = _key("GGA,RMC,VTG,HDT,GST", doc="comma-separated sentence types, in sending order")
    quality: int = _key(6, choices=(1, 2, 4, 5, 6), doc="GGA fix quality of a converged estimate (6 = estimated)")
    satellites: int = _key(12, lo=3, hi=99, doc="GGA satellites-in-use field (gpsd reads fewer than 3 as no fix)")
    uere_m: float = _key(1.0, unit="m", lo=0.01, hi=100.0, doc="HDOP field = horizontal RMS error / this")
    min_rate_hz: float = _key(10.0, unit="1/s", lo=1.0, hi=50.0,
                              doc="rate floor: the latest estimate is repeated (dead-reckoned) when the filter is slower")
    max_rate_hz: float = _key(20.0, unit="1/s", lo=1.0, hi=100.0, doc="faster snapshots are coalesced to this")
    stale_after_s: float = _key(1.0, unit="s", lo=0.1, hi=10.0,
                                doc="a snapshot older than this is repeated as no fix")
    max_clients: int = _key(128, lo=1, hi=1024, doc="TCP clients at once; more are closed on connect")
    client_buffer_bytes: int = _key(16384, unit="B", lo=1024, hi=1_048_576,
                                    doc="unsent bytes per client before it is dropped as too slow")
    client_stall_s: float = _key(2.0, unit="s", lo=0.1, hi=60.0,
                                 doc="a client that takes no byte for this long while data waits is dropped")
    socket_send_buffer_bytes: int = _key(8192, unit="B", lo=0, hi=4_194_304,
                                         doc="kernel send buffer per client (SO_SNDBUF; 0 = the kernel's): "
                                             "bounds the stale sentences a slow client has queued")
    serial_port: str = _key("", doc="serial device to write the sentences to as well; empty = none")
    serial_baud: int = _key(115200, unit="Bd", choices=(4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800),
                            doc="serial speed")
    serial_retry_s: float = _key(1.0, unit="s", lo=0.1, hi=60.0, doc="wait before reopening a failed serial port")

    def __post_init__(self) -> None:
        self.check("<settings>")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<dict>") -> NmeaSettings:
        """From a parsed [nmea_output] table; errors name `source`, the section and the key."""
        return settings_from_mapping(cls, SECTION, data, source)

    def check(self, source: str) -> None:
        """Every key's type and range, and the checks across keys; ConfigError naming `source`."""
        check_fields(self, SECTION, source)
        try:
            check_talker(self.talker)
        except ValueError as exc:
            raise ConfigError(source, str(exc), section=SECTION, key="talker") from None
        types = self.sentence_types
        unknown = [t for t in types if t not in SENTENCE_TYPES]
        if unknown or not types or len(set(types)) != len(types):
            raise ConfigError(source, f"must name each of {', '.join(SENTENCE_TYPES)} at most once, comma-separated "
                              f"(got {self.sentences!r})", section=SECTION, key="sentences")
        if "GGA" not in types and "RMC" not in types:
            raise ConfigError(source, "must include GGA or RMC (the sentences with a position)",
                              section=SECTION, key="sentences")
        if self.max_rate_hz < self.min_rate_hz:
            raise ConfigError(source, f"must be at least min_rate_hz ({self.min_rate_hz:g} 1/s; got "
                              f"{self.max_rate_hz:g} 1/s)", section=SECTION, key="max_rate_hz")
        if self.stale_after_s < 1.0 / self.min_rate_hz:
            raise ConfigError(source, f"must be at least 1/min_rate_hz ({1.0 / self.min_rate_hz:g} s)",
                              section=SECTION, key="stale_after_s")

    @property
    def sentence_types(self) -> tuple[str, ...]:
        return tuple(t.strip().upper() for t in self.sentences.split(",") if t.strip())


class _Client:
    __slots__ = ("sock", "addr", "buf", "last_progress", "writing", "bytes_sent")

    def __init__(self, sock: socket.socket, addr: Any, now: float) -> None:
        self.sock = sock
        self.addr = addr
        self.buf = bytearray()
        self.last_progress = now
        self.writing = False
        self.bytes_sent = 0


class NmeaServer:
    """Streams the sentences of each new snapshot of `hub` to every TCP client (module docstring)."""

    def __init__(self, hub: StatusHub, settings: NmeaSettings | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.hub = hub
        self.settings = settings if settings is not None else NmeaSettings()
        self._clock = clock
        self._lock = threading.Lock()
        self._changed = threading.Condition()  # notified when clients come and go, and per payload
        self._incoming: ApplianceStatus | None = None  # newest snapshot not yet sent
        self._incoming_at = 0.0
        self._current: ApplianceStatus | None = None  # the snapshot repeats are made from
        self._current_at = 0.0
        self._utc_value: float | None = None
        self._utc_first_at = 0.0
        self._last_centis: int | None = None
        self._last_send = -math.inf
        self._floor_due = math.inf  # when a repeat is due (on a fixed grid, so jitter does not lower the rate)
        self._clients: dict[int, _Client] = {}
        self._listen: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._sel: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._unsubscribe: Callable[[], None] | None = None
        self._serial: _SerialWriter | None = None
        self._started = False
        self._stopped = False
        self.counts = dict(accepted=0, rejected=0, dropped_slow=0, dropped_stalled=0, disconnected=0,
                           snapshots=0, repeats=0, stale=0, coalesced=0, payloads=0, bytes_queued=0,
                           bytes_received=0, errors=0)

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> NmeaServer:
        """Listen and serve in background threads; a port in use is a DeviceError. Idempotent;
        a stopped server is not restarted (make a new one)."""
        if self._stopped:
            raise RuntimeError("a stopped server cannot be restarted; make a new one")
        if self._started:
            return self
        s = self.settings
        listen = listen_socket(s.host, s.port, "NMEA TCP server", SECTION, backlog=64)
        self._listen = listen
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(listen, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        if s.serial_port:
            self._serial = _SerialWriter(s.serial_port, s.serial_baud, s.serial_retry_s).start()
        self._started = True
        self._thread = threading.Thread(target=self._run, name="nmea-server", daemon=True)
        self._thread.start()
        self._unsubscribe = self.hub.subscribe(self._on_status)
        latest = self.hub.latest()
        if latest is not None:
            self._on_status(latest)
        logger.info("NMEA server listening on %s:%d", *self.address[:2])
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop serving and close every socket; idempotent, never raises."""
        if self._stopped or not self._started:  # a server is started once and stopped once
            return
        self._stopped = True
        if self._unsubscribe is not None:
            self._unsubscribe()
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._serial is not None:
            self._serial.stop(timeout_s)
        for sock in (self._listen, self._wake_r, self._wake_w):
            if sock is not None:
                try:
                    sock.close()
                except OSError:
                    pass

    def __enter__(self) -> NmeaServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def address(self) -> tuple:
        """(host, port) actually bound: the port is the free one picked when settings.port is 0."""
        if self._listen is None:
            raise RuntimeError("the NMEA server is not started")
        return self._listen.getsockname()

    @property
    def port(self) -> int:
        return self.address[1]

    def stats(self) -> dict[str, Any]:
        with self._lock:
            out: dict[str, Any] = dict(self.counts, clients=len(self._clients))
        if self._serial is not None:
            out["serial"] = self._serial.stats()
        return out

    def wait_until(self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float) -> bool:
        """Wait until `predicate(stats())` holds (checked whenever a client comes or goes, or a
        payload leaves); False on timeout. For tests and the doctor, not for the hot path."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not predicate(self.stats()):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)
        return True

    def _notify(self) -> None:
        with self._changed:
            self._changed.notify_all()

    # -- publisher side (the filter's thread): never blocks ------------------------------------
    def _on_status(self, status: ApplianceStatus) -> None:
        with self._lock:
            if self._incoming is not None:
                self.counts["coalesced"] += 1
            self._incoming, self._incoming_at = status, self._clock()
        self._wake()

    def _wake(self) -> None:
        w = self._wake_w
        if w is None:
            return
        try:
            w.send(b"\0")
        except (BlockingIOError, InterruptedError):
            pass  # a wake-up is pending already
        except OSError:
            pass  # closed by stop()

    # -- the I/O thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        sel = self._sel
        assert sel is not None
        failures = 0
        while not self._stop.is_set():
            try:
                self._step(sel)
            except Exception:  # never expected: say so, keep the output running, do not spin
                failures += 1
                with self._lock:
                    self.counts["errors"] += 1
                if failures <= 3 or failures % 100 == 0:
                    logger.exception("NMEA server loop failed (%d times)", failures)
                self._stop.wait(0.1)
        for client in list(self._clients.values()):
            self._drop(client, None)
        try:
            sel.close()
        except OSError:
            pass

    def _step(self, sel: selectors.BaseSelector) -> None:
        """One select round: accept, read, write, then send what is due and drop stalled clients."""
        timeout = self._due_in(self._clock())
        for key, mask in sel.select(timeout):
            what = key.data
            if what == "listen":
                self._accept()
            elif what == "wake":
                self._drain_wake()
            else:
                client = what
                if mask & selectors.EVENT_READ:
                    self._read(client)
                if mask & selectors.EVENT_WRITE and client.sock.fileno() in self._clients:
                    self._flush(client, self._clock())
        if self._stop.is_set():
            return
        now = self._clock()
        self._maybe_send(now)
        self._check_stalls(now)

    def _due_in(self, now: float) -> float | None:
        """Seconds until the next send is due (None: nothing to send until woken)."""
        s = self.settings
        with self._lock:
            incoming = self._incoming is not None
        if incoming:
            return max(0.0, self._last_send + 1.0 / s.max_rate_hz - now)
        if self._current is None:
            return None
        return max(0.0, self._floor_due - now)

    def _maybe_send(self, now: float) -> None:
        s = self.settings
        with self._lock:
            incoming, incoming_at = self._incoming, self._incoming_at
            if incoming is not None and now >= self._last_send + 1.0 / s.max_rate_hz:
                self._incoming = None
            else:
                incoming = None
        if incoming is not None:
            self._current, self._current_at = incoming, incoming_at
            if incoming.utc_s != self._utc_value:
                self._utc_value, self._utc_first_at = incoming.utc_s, incoming_at
            status = dead_reckon(incoming, now - incoming_at) if now > incoming_at else incoming
            self.counts["snapshots"] += 1
        elif self._current is not None and now >= self._floor_due:
            age = now - self._current_at
            if age > s.stale_after_s:
                status = dataclasses.replace(self._current, converged=False)
                self.counts["stale"] += 1
            else:
                status = dead_reckon(self._current, age)
                self.counts["repeats"] += 1
        else:
            return
        utc = None
        if self._utc_value is not None:
            centis = round((self._utc_value + (now - self._utc_first_at)) * 100.0)
            if self._last_centis is not None and centis <= self._last_centis:
                centis = self._last_centis + 1
            self._last_centis = centis
            utc = centis / 100.0
        lines = sentences(status, talker=s.talker, quality=s.quality, satellites=s.satellites, uere_m=s.uere_m,
                          types=s.sentence_types, utc_s=utc)
        payload = encode(lines)
        period = 1.0 / s.min_rate_hz
        if incoming is not None or now - self._floor_due >= period:
            self._floor_due = now + period  # a new snapshot restarts the grid; so does a lag of a whole period
        else:
            self._floor_due += period  # a repeat a little late: the next one comes a little sooner
        self._last_send = now
        self.counts["payloads"] += 1
        if self._serial is not None:
            self._serial.offer(payload)
        for client in list(self._clients.values()):
            if len(client.buf) + len(payload) > s.client_buffer_bytes:
                self._drop(client, "dropped_slow")
                continue
            if not client.buf:
                client.last_progress = now  # the stall clock runs only while data waits
            client.buf += payload
            self.counts["bytes_queued"] += len(payload)
            self._flush(client, now)
        self._notify()

    def _accept(self) -> None:
        listen = self._listen
        assert listen is not None and self._sel is not None
        for _ in range(64):  # bounded work per wake-up
            try:
                sock, addr = listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE and friends: keep serving the clients we have
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    logger.warning("NMEA server cannot accept: %s", exc)
                    self.counts["errors"] += 1
                return
            if len(self._clients) >= self.settings.max_clients:
                with self._lock:
                    self.counts["rejected"] += 1
                try:
                    sock.close()
                except OSError:
                    pass
                continue
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if self.settings.socket_send_buffer_bytes:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.settings.socket_send_buffer_bytes)
            except OSError:
                pass
            client = _Client(sock, addr, self._clock())
            with self._lock:
                self._clients[sock.fileno()] = client
                self.counts["accepted"] += 1
            self._sel.register(sock, selectors.EVENT_READ, client)
            self._notify()

    def _drain_wake(self) -> None:
        r = self._wake_r
        assert r is not None
        try:
            while r.recv(RECV_BYTES):
                pass
        except (BlockingIOError, InterruptedError):
            pass

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(client, "disconnected")
            return
        if not data:
            self._drop(client, "disconnected")
            return
        self.counts["bytes_received"] += len(data)  # discarded: this is an output

    def _flush(self, client: _Client, now: float) -> None:
        if not client.buf:
            return
        try:
            n = client.sock.send(client.buf)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            self._drop(client, "disconnected")
            return
        if n:
            del client.buf[:n]
            client.bytes_sent += n
            client.last_progress = now
        want_write = bool(client.buf)
        if want_write != client.writing and self._sel is not None:
            client.writing = want_write
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            self._sel.modify(client.sock, events, client)

    def _check_stalls(self, now: float) -> None:
        limit = self.settings.client_stall_s
        for client in list(self._clients.values()):
            if client.buf and now - client.last_progress > limit:
                self._drop(client, "dropped_stalled")

    def _drop(self, client: _Client, reason: str | None) -> None:
        sock = client.sock
        try:
            fd = sock.fileno()
        except OSError:
            fd = -1
        with self._lock:
            if fd in self._clients:
                del self._clients[fd]
            if reason is not None:
                self.counts[reason] += 1
        self._notify()
        if reason in ("dropped_slow", "dropped_stalled"):
            logger.info("NMEA client %s dropped (%s)", client.addr, reason.replace("_", " "))
        if self._sel is not None and fd >= 0:
            try:
                self._sel.unregister(sock)
            except (KeyError, ValueError):
                pass
        try:
            sock.close()
        except OSError:
            pass


class _SerialWriter:
    """Writes the newest payload to a serial port; a slot of one, so a slow port only skips."""

    def __init__(self, port: str, baud: int, retry_s: float, write_timeout_s: float = 0.5) -> None:
        self.port = port
        self.baud = baud
        self.retry_s = retry_s
        self.write_timeout_s = write_timeout_s
        self._cond = threading.Condition()
        self._payload: bytes | None = None
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="nmea-serial", daemon=True)
        self.counts = dict(opens=0, open_failures=0, payloads=0, bytes=0, skipped=0, timeouts=0, errors=0)
        self.last_error = ""

    def start(self) -> _SerialWriter:
        self._thread.start()
        return self

    def offer(self, payload: bytes) -> None:
        with self._cond:
            if self._payload is not None:
                self.counts["skipped"] += 1
            self._payload = payload
            self._cond.notify()

    def stop(self, timeout_s: float = 2.0) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout_s)

    def stats(self) -> dict[str, Any]:
        return dict(self.counts, port=self.port, baud=self.baud, last_error=self.last_error)

    def _wait(self, timeout_s: float | None) -> bool:
        """Wait for the stop flag or a payload; True when stopping."""
        with self._cond:
            self._cond.wait_for(lambda: self._stop or self._payload is not None, timeout_s)
            return self._stop

    def _run(self) -> None:
        import serial  # pyserial

        ser = None
        while True:
            if ser is None:
                try:
                    ser = serial.Serial(self.port, self.baud, write_timeout=self.write_timeout_s, timeout=0,
                                        exclusive=True)
                    self.counts["opens"] += 1
                except (serial.SerialException, OSError, ValueError) as exc:
                    self.counts["open_failures"] += 1
                    self.last_error = f"cannot open: {exc}"
                    if self.counts["open_failures"] == 1:
                        logger.warning("NMEA serial output %s: %s; retrying every %g s", self.port, exc, self.retry_s)
                    with self._cond:
                        self._cond.wait_for(lambda: self._stop, self.retry_s)
                        if self._stop:
                            return
                    continue
            if self._wait(None):
                break
            with self._cond:
                payload, self._payload = self._payload, None
            if payload is None:
                continue
            try:
                ser.write(payload)
                self.counts["payloads"] += 1
                self.counts["bytes"] += len(payload)
            except serial.SerialTimeoutException:
                self.counts["timeouts"] += 1  # nobody reads the port (or flow control holds it): skip
            except (serial.SerialException, OSError) as exc:
                self.counts["errors"] += 1
                self.last_error = f"write failed: {exc}"
                logger.warning("NMEA serial output %s: %s; reopening", self.port, exc)
                _close(ser)
                ser = None
        if ser is not None:
            _close(ser)


def _close(ser: Any) -> None:
    try:
        ser.close()
    except (OSError, TypeError, AttributeError):
        pass


__all__ = ["SECTION", "NmeaServer", "NmeaSettings"]
