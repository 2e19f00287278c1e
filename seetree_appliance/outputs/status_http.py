"""The JSON status of the appliance over HTTP: the latest snapshot, a Server-Sent Events stream, health.

    server = StatusHttpServer(hub, HttpSettings(port=8080)).start()
    # GET /api/status   the latest ApplianceStatus.as_dict() as JSON (?particles=1 adds the sample)
    # GET /api/stream   text/event-stream: one `event: status` per snapshot, `id:` = seq (?particles=1 too)
    # GET /healthz      200 {"ok": true, ...} while snapshots are fresh, else 503
    # GET /api/sim/truth (simulated devices only) the estimate beside the simulated truth
    server.stop()     # idempotent; closes every connection, returns within about a second

Standard library only (no framework): a small HTTP/1.1 server written for bounds rather than
features. An accept thread hands each connection to its own thread, at most `max_clients` at
once; the one over the cap gets a 503 and is closed. Per connection:

- the request head (request line + headers) must arrive within `request_timeout_s` in all
  (a slow-loris client is cut off, 408), the request line within `max_request_line_bytes`
  (414), the headers within `max_header_bytes` and `max_headers` (431); a body only with a
  Content-Length up to `max_body_bytes` (413; chunked bodies: 501);
- the target must be an origin-form path ("/..."), without NUL, backslash, or a ".." segment
  once percent-decoded (400): nothing here maps a path to a file, and the static files a later
  issue serves get the same check; any other path is a 404 with a JSON body;
- every response is `Connection: close` (one request per connection: simple and bounded; the
  tablet keeps one /api/stream open rather than polling);
- a write that cannot complete within `write_timeout_s` drops the client.

The stream has no per-client queue: each stream thread waits on the hub for a snapshot newer
than the one it sent last (`StatusHub.wait_newer`) and sends the newest, at most
`stream_max_rate_hz`; a slow client skips snapshots and never slows the filter's publish.
SSE rather than WebSocket: the data flows one way, the browser's EventSource reconnects by
itself, it is plain HTTP under the same bounds, and it needs no library; the controls a later
issue adds are small POSTs. Later issues add routes with `add_route`.
"""

from __future__ import annotations

import json
import logging
import math
import selectors
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError
from seetree_appliance.outputs import check_fields, listen_socket, settings_from_mapping
from seetree_appliance.runtime.status import ApplianceStatus, StatusHub

logger = logging.getLogger("seetree.outputs")

SECTION = "http_output"
_key = tomlschema.key
SERVER_NAME = "seetree-appliance"
REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed",
           408: "Request Timeout", 413: "Content Too Large", 414: "URI Too Long",
           431: "Request Header Fields Too Large", 500: "Internal Server Error", 501: "Not Implemented",
           503: "Service Unavailable", 505: "HTTP Version Not Supported"}


@dataclass(frozen=True)
class HttpSettings:
    """[http_output] The JSON status server (and, later, the tablet page)."""

    enabled: bool = _key(True, doc="serve HTTP at all")
    host: str = _key("0.0.0.0", doc="address to listen on (0.0.0.0: every interface, 127.0.0.1: this machine)")
    port: int = _key(8080, lo=0, hi=65535, doc="TCP port (0 picks a free one)")
    max_clients: int = _key(128, lo=1, hi=1024, doc="connections at once (streams included); more get 503")
    max_request_line_bytes: int = _key(2048, unit="B", lo=256, hi=65536, doc="longest request line (414 beyond)")
    max_header_bytes: int = _key(8192, unit="B", lo=1024, hi=65536, doc="all header lines together (431 beyond)")
    max_headers: int = _key(64, lo=4, hi=256, doc="header lines per request (431 beyond)")
    max_body_bytes: int = _key(4096, unit="B", lo=0, hi=1_048_576, doc="largest request body (413 beyond)")
    request_timeout_s: float = _key(5.0, unit="s", lo=0.1, hi=120.0,
                                    doc="the whole request (head and body) must arrive within this (408)")
    write_timeout_s: float = _key(2.0, unit="s", lo=0.1, hi=60.0,
                                  doc="a client that takes a response this slowly is dropped")
    stream_max_rate_hz: float = _key(20.0, unit="1/s", lo=0.5, hi=100.0,
                                     doc="most snapshots per second on /api/stream (the newest wins)")
    keepalive_s: float = _key(15.0, unit="s", lo=1.0, hi=300.0, doc="an SSE comment after this long without a snapshot")
    stale_after_s: float = _key(2.0, unit="s", lo=0.1, hi=60.0,
                                doc="/healthz answers 503 when the newest snapshot is older than this")

    def __post_init__(self) -> None:
        self.check("<settings>")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<dict>") -> HttpSettings:
        """From a parsed [http_output] table; errors name `source`, the section and the key."""
        return settings_from_mapping(cls, SECTION, data, source)

    def check(self, source: str) -> None:
        check_fields(self, SECTION, source)
        if not self.host.strip():
            raise ConfigError(source, "must not be empty (0.0.0.0 listens on every interface)",
                              section=SECTION, key="host")


# -- requests and responses -----------------------------------------------------------------------
class HttpError(Exception):
    """An error answer: status code and a message for the JSON body."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = dict(headers or {})


@dataclass(frozen=True)
class Request:
    method: str
    target: str  # as sent
    path: str  # percent-decoded, without the query
    query: dict[str, str]
    version: str
    headers: dict[str, str]  # names lower-cased; a repeated header keeps the last value
    body: bytes
    client: Any


@dataclass
class Response:
    status: int = 200
    body: bytes = b""
    content_type: str = "application/json; charset=utf-8"
    headers: dict[str, str] = field(default_factory=dict)
    stream: Iterator[bytes] | None = None  # sent after the head until exhausted (no Content-Length)


def json_safe(value: Any) -> Any:
    """Non-finite floats as null (JSON has no NaN), tuples as lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def json_bytes(data: Any) -> bytes:
    return json.dumps(json_safe(data), separators=(",", ":"), allow_nan=False).encode("utf-8")


def json_response(data: Any, status: int = 200, headers: Mapping[str, str] | None = None) -> Response:
    return Response(status, json_bytes(data), headers=dict(headers or {}))


def status_json(status: ApplianceStatus, with_particles: bool = False) -> bytes:
    """One snapshot as the JSON the endpoints send: `ApplianceStatus.as_dict()`, NaN as null."""
    return json_bytes(status.as_dict(with_particles=with_particles))


def check_path(raw_path: str) -> str:
    """The percent-decoded path of a request target, or HttpError 400 when it could escape."""
    if not raw_path.startswith("/"):
        raise HttpError(400, "the request target must be a path starting with /")
    try:
        path = urllib.parse.unquote(raw_path, errors="strict") if "%" in raw_path else raw_path
    except UnicodeDecodeError:
        raise HttpError(400, "bad path (not UTF-8)") from None
    if "\x00" in path or "\\" in path or any(part == ".." for part in path.split("/")):
        raise HttpError(400, "bad path")
    return path


SIM_TRUTH_PATH = "/api/sim/truth"


def sim_truth_route(hub: StatusHub, truth_at: Callable[[float], Mapping[str, Any] | None]
                    ) -> Callable[[Request], Response]:
    """GET /api/sim/truth, served only by an appliance on simulated devices (the fault suite and
    tests measure localization through it): the latest snapshot's estimate beside the simulated
    vehicle at that snapshot's time, the error between them, and the drive time now. `truth_at`:
    monotonic time -> {"drive_time_s", "x_m", "y_m", "heading_rad"} (None before the drive starts).
    Every answer says `"simulation_only": true`; a real appliance has no such route (404)."""

    def handler(request: Request) -> Response:
        now = time.monotonic()
        status = hub.latest()
        truth_now = truth_at(now)
        body: dict[str, Any] = {"simulation_only": True, "monotonic_s": now,
                                "drive_time_s": None if truth_now is None else truth_now["drive_time_s"],
                                "seq": None, "snapshot_monotonic_s": None, "state": None, "converged": False,
                                "estimate_xy_m": None, "truth_xy_m": None, "truth_heading_rad": None,
                                "error_m": None}
        if status is not None:
            body.update(seq=status.seq, snapshot_monotonic_s=status.monotonic_s, state=status.state,
                        converged=bool(status.converged))
            truth = truth_at(status.monotonic_s)
            if truth is not None:
                body.update(truth_xy_m=[truth["x_m"], truth["y_m"]], truth_heading_rad=truth["heading_rad"],
                            snapshot_drive_time_s=truth["drive_time_s"])
            if status.x_m is not None and status.y_m is not None:
                body["estimate_xy_m"] = [status.x_m, status.y_m]
                if truth is not None:
                    body["error_m"] = math.hypot(status.x_m - truth["x_m"], status.y_m - truth["y_m"])
        return json_response(body, headers={"Cache-Control": "no-store"})

    return handler


class _HeadError(Exception):
    pass


class StatusHttpServer:
    """Serves the hub's snapshots as JSON (module docstring)."""

    def __init__(self, hub: StatusHub, settings: HttpSettings | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.hub = hub
        self.settings = settings if settings is not None else HttpSettings()
        self._clock = clock
        self._lock = threading.Lock()
        self._routes: dict[str, tuple[Callable[[Request], Response], tuple[str, ...]]] = {}
        self._prefix_routes: list[tuple[str, Callable[[Request], Response], tuple[str, ...]]] = []
        self._connections: dict[threading.Thread, socket.socket] = {}
        self._stop = threading.Event()
        self._listen: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._started = False
        self._stopped = False
        # (seq, when it was published, on this server's clock): stamped by a hub subscription, so
        # that /healthz measures a snapshot's age from its publish, not from the first /healthz
        # call to see it (a hung filter's last snapshot must not look fresh to a new client).
        self._latest_seen: tuple[int, float] | None = None
        self._unsubscribe: Callable[[], None] | None = None
        self.counts: dict[str, Any] = dict(accepted=0, rejected_busy=0, requests=0, streams=0, stream_events=0,
                                           dropped_slow=0, errors=0, statuses={})
        self.add_route("/api/status", self._get_status)
        self.add_route("/api/stream", self._get_stream)
        self.add_route("/healthz", self._get_health)

    def add_route(self, path: str, handler: Callable[[Request], Response],
                  methods: tuple[str, ...] = ("GET", "HEAD"), *, prefix: bool = False) -> None:
        """Serve `path` with `handler(request) -> Response` (HEAD sends the head only). An exact
        match by default; `prefix=True` serves every path under `path` (which must end in "/"),
        the longest prefix winning, e.g. add_route("/static/", serve_file, prefix=True). The
        request's `path` is already percent-decoded and free of ".." segments (`check_path`)."""
        methods = tuple(m.upper() for m in methods)
        if not prefix:
            self._routes[path] = (handler, methods)
            return
        if not path.endswith("/"):
            raise ValueError(f"a prefix route must end in '/': {path!r}")
        self._prefix_routes = sorted([r for r in self._prefix_routes if r[0] != path] + [(path, handler, methods)],
                                     key=lambda r: -len(r[0]))

    def routes(self) -> dict[str, tuple[str, ...]]:
        """Every route served: path (a prefix route's ends in "/") -> its methods."""
        out = {path: methods for path, (_, methods) in self._routes.items()}
        out.update({path: methods for path, _, methods in self._prefix_routes})
        return out

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> StatusHttpServer:
        """Listen and serve in background threads; a port in use is a DeviceError. Idempotent;
        a stopped server is not restarted (make a new one)."""
        if self._stopped:
            raise RuntimeError("a stopped server cannot be restarted; make a new one")
        if self._started:
            return self
        s = self.settings
        self._listen = listen_socket(s.host, s.port, "status HTTP server", SECTION)
        self._wake_r, self._wake_w = socket.socketpair()
        self._started = True
        self._unsubscribe = self.hub.subscribe(self._on_publish)
        latest = self.hub.latest()
        if latest is not None:
            self._on_publish(latest)
        self._thread = threading.Thread(target=self._accept_loop, name="status-http", daemon=True)
        self._thread.start()
        logger.info("status HTTP server listening on %s:%d", *self.address[:2])
        return self

    def _on_publish(self, status: ApplianceStatus) -> None:
        """A hub subscriber (the publisher's thread): note when a new snapshot arrived; never blocks."""
        now = self._clock()
        with self._lock:
            if self._latest_seen is None or self._latest_seen[0] != status.seq:
                self._latest_seen = (status.seq, now)

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop accepting, cut every connection (streams included) and join their threads."""
        if self._stopped or not self._started:  # a server is started once and stopped once
            return
        self._stopped = True
        deadline = time.monotonic() + timeout_s
        if self._unsubscribe is not None:
            self._unsubscribe()
        self._stop.set()
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(max(0.0, deadline - time.monotonic()))
        with self._lock:
            connections = list(self._connections.items())
        for _, sock in connections:
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes a thread blocked in recv or send
            except OSError:
                pass
        for thread, _ in connections:
            thread.join(max(0.0, deadline - time.monotonic()))
        for sock in (self._listen, self._wake_r, self._wake_w):
            try:
                sock.close()
            except OSError:
                pass

    def __enter__(self) -> StatusHttpServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def address(self) -> tuple:
        if self._listen is None:
            raise RuntimeError("the status HTTP server is not started")
        return self._listen.getsockname()

    @property
    def port(self) -> int:
        return self.address[1]

    @property
    def url(self) -> str:
        host = self.address[0]
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{host}:{self.port}"

    def stats(self) -> dict[str, Any]:
        with self._lock:
            out = dict(self.counts, statuses=dict(self.counts["statuses"]), clients=len(self._connections))
        return out

    # -- accepting -----------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._listen, selectors.EVENT_READ, "listen")
        sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        failures = 0
        while not self._stop.is_set():
            try:
                for key, _ in sel.select(None):
                    if key.data == "listen" and not self._stop.is_set():
                        self._accept_some()
            except Exception:  # never expected: say so, keep serving, do not spin
                failures += 1
                self._count("errors")
                if failures <= 3 or failures % 100 == 0:
                    logger.exception("status HTTP accept loop failed (%d times)", failures)
                self._stop.wait(0.1)
        sel.close()

    def _accept_some(self) -> None:
        for _ in range(64):
            try:
                sock, addr = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE etc.: keep the connections we have
                logger.warning("status HTTP server cannot accept: %s", exc)
                self._count("errors")
                return
            with self._lock:
                busy = len(self._connections) >= self.settings.max_clients
                if busy:
                    self.counts["rejected_busy"] += 1
                else:
                    self.counts["accepted"] += 1
            if busy:
                self._reject_busy(sock)
                continue
            thread = threading.Thread(target=self._serve_connection, args=(sock, addr),
                                      name="status-http-client", daemon=True)
            with self._lock:
                self._connections[thread] = sock
            thread.start()

    def _reject_busy(self, sock: socket.socket) -> None:
        body = json_bytes({"error": "too many clients", "status": 503})
        head = _head(503, "application/json; charset=utf-8", len(body), {"Retry-After": "1"})
        try:
            sock.setblocking(False)
            sock.send(head + body)  # a fresh socket's buffer takes it; if not, the client gets a reset
        except OSError:
            pass
        _close(sock)

    # -- one connection ------------------------------------------------------------------------
    def _serve_connection(self, sock: socket.socket, addr: Any) -> None:
        status = 0
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                request = self._read_request(sock, addr)
                response = self._dispatch(request)
            except HttpError as exc:
                request = None
                response = json_response({"error": exc.message, "status": exc.status}, exc.status, exc.headers)
            status = response.status
            self._count_status(status)
            sock.settimeout(self.settings.write_timeout_s)
            head_only = request is not None and request.method == "HEAD"
            length = None if response.stream is not None else len(response.body)
            sock.sendall(_head(status, response.content_type, length, response.headers))
            if head_only:
                return
            if response.stream is None:
                sock.sendall(response.body)
                if request is None:
                    _linger(sock)
                return
            for chunk in response.stream:
                if self._stop.is_set():
                    break
                sock.sendall(chunk)
        except TimeoutError:
            self._count("dropped_slow")
        except OSError:
            pass  # the client went away
        except Exception:
            logger.exception("status HTTP: error serving %s", addr)
            self._count("errors")
        finally:
            _close(sock)
            with self._lock:
                self._connections.pop(threading.current_thread(), None)
            logger.debug("status HTTP %s -> %s", addr, status)

    def _read_request(self, sock: socket.socket, addr: Any) -> Request:
        s = self.settings
        deadline = self._clock() + s.request_timeout_s
        buf = bytearray()
        limit = s.max_request_line_bytes + s.max_header_bytes + 4
        while True:
            end = _head_end(buf)
            if end >= 0:
                break
            first_nl = buf.find(b"\n")
            if (first_nl < 0 and len(buf) > s.max_request_line_bytes) or first_nl > s.max_request_line_bytes:
                raise HttpError(414, f"request line longer than {s.max_request_line_bytes} bytes")
            if len(buf) > limit:
                raise HttpError(431, f"request headers longer than {s.max_header_bytes} bytes")
            data = self._recv(sock, deadline, limit + 1 - len(buf))
            if not data:
                raise OSError("client closed before a whole request")
            buf += data
        head, rest = bytes(buf[:end]), bytes(buf[end:])
        lines = head.replace(b"\r\n", b"\n").split(b"\n")
        if len(lines[0]) > s.max_request_line_bytes:
            raise HttpError(414, f"request line longer than {s.max_request_line_bytes} bytes")
        if len(head) - len(lines[0]) > s.max_header_bytes:
            raise HttpError(431, f"request headers longer than {s.max_header_bytes} bytes")
        try:
            line = lines[0].decode("ascii")
        except UnicodeDecodeError:
            raise HttpError(400, "the request line is not ASCII") from None
        parts = line.split(" ")
        if len(parts) != 3 or not all(parts):
            raise HttpError(400, "malformed request line")
        method, target, version = parts
        if not version.startswith("HTTP/1."):
            raise HttpError(505 if version.startswith("HTTP/") else 400, "only HTTP/1.x is served")
        if not method.isascii() or not method.isalpha() or not method.isupper():
            raise HttpError(400, "malformed method")
        headers: dict[str, str] = {}
        header_lines = [h for h in lines[1:] if h]
        if len(header_lines) > s.max_headers:
            raise HttpError(431, f"more than {s.max_headers} header lines")
        for raw in header_lines:
            name, sep, value = raw.partition(b":")
            if not sep or not name or name != name.strip() or b" " in name:
                raise HttpError(400, "malformed header line")
            try:
                headers[name.decode("ascii").lower()] = value.strip().decode("latin-1")
            except UnicodeDecodeError:
                raise HttpError(400, "malformed header name") from None
        body = b""
        if "transfer-encoding" in headers:
            raise HttpError(501, "chunked request bodies are not accepted")
        if "content-length" in headers:
            try:
                length = int(headers["content-length"])
            except ValueError:
                raise HttpError(400, "bad Content-Length") from None
            if length < 0:
                raise HttpError(400, "bad Content-Length")
            if length > s.max_body_bytes:
                raise HttpError(413, f"request body larger than {s.max_body_bytes} bytes")
            body = rest[:length]
            while len(body) < length:
                data = self._recv(sock, deadline, length - len(body))
                if not data:
                    raise OSError("client closed before the whole body")
                body += data
        raw_path, _, raw_query = target.partition("?")
        path = check_path(raw_path)
        try:
            query = dict(urllib.parse.parse_qsl(raw_query, keep_blank_values=True, max_num_fields=32,
                                                errors="strict")) if raw_query else {}
        except (ValueError, UnicodeDecodeError):
            raise HttpError(400, "malformed query") from None
        return Request(method, target, path, query, version, headers, body, addr)

    def _recv(self, sock: socket.socket, deadline: float, most: int) -> bytes:
        """Some bytes (b"" at EOF) before `deadline`, else HttpError 408."""
        while True:
            remaining = deadline - self._clock()
            if remaining <= 0 or self._stop.is_set():
                raise HttpError(408, "the request did not arrive in time")
            sock.settimeout(min(remaining, 0.25))  # short slices: stop() and the deadline are seen promptly
            try:
                return sock.recv(max(1, min(most, 4096)))
            except TimeoutError:
                continue

    def _dispatch(self, request: Request) -> Response:
        with self._lock:
            self.counts["requests"] += 1
        route = self._routes.get(request.path)
        if route is None:
            route = next(((h, m) for p, h, m in self._prefix_routes if request.path.startswith(p)), None)
        if route is None:
            raise HttpError(404, f"no such path: {request.path}")
        handler, methods = route
        if request.method not in methods:
            raise HttpError(405, f"{request.method} is not allowed here", {"Allow": ", ".join(methods)})
        try:
            return handler(request)
        except HttpError:
            raise
        except Exception:
            logger.exception("status HTTP: handler for %s failed", request.path)
            self._count("errors")
            raise HttpError(500, "internal error") from None

    # -- endpoints -------------------------------------------------------------------------------
    def _get_status(self, request: Request) -> Response:
        status = self.hub.latest()
        if status is None:
            raise HttpError(503, "no status yet (the appliance is starting)", {"Retry-After": "1"})
        particles = request.query.get("particles", "") in ("1", "true", "yes")
        return Response(200, status_json(status, with_particles=particles), headers={"Cache-Control": "no-store"})

    def _get_health(self, request: Request) -> Response:
        status = self.hub.latest()
        now = self._clock()
        if status is None:
            return json_response({"ok": False, "reason": "no status yet", "seq": None, "state": None,
                                  "age_s": None}, 503, {"Cache-Control": "no-store"})
        with self._lock:
            if self._latest_seen is None or self._latest_seen[0] != status.seq:
                self._latest_seen = (status.seq, now)
            age = now - self._latest_seen[1]
        ok = age <= self.settings.stale_after_s
        body = {"ok": ok, "reason": "" if ok else f"no new status for {age:.1f} s", "seq": status.seq,
                "state": status.state, "converged": status.converged, "age_s": round(age, 3)}
        return json_response(body, 200 if ok else 503, {"Cache-Control": "no-store"})

    def _get_stream(self, request: Request) -> Response:
        with self._lock:
            self.counts["streams"] += 1
        particles = request.query.get("particles", "") in ("1", "true", "yes")
        return Response(200, content_type="text/event-stream; charset=utf-8",
                        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
                        stream=self._events(particles))

    def _events(self, with_particles: bool = False) -> Iterator[bytes]:
        s = self.settings
        yield b"retry: 1000\n\n"
        last_seq = -1
        last_sent = -math.inf
        last_output = self._clock()
        min_gap = 1.0 / s.stream_max_rate_hz
        while not self._stop.is_set():
            now = self._clock()
            gap = last_sent + min_gap - now
            if gap > 0:
                self._stop.wait(gap)  # rate limit: the newest snapshot is taken after the wait
                continue
            status = self.hub.latest()
            if status is None or status.seq <= last_seq:
                status = self.hub.wait_newer(last_seq, timeout_s=0.1)
            if status is not None and status.seq > last_seq:
                last_seq, last_sent = status.seq, self._clock()
                last_output = last_sent
                with self._lock:
                    self.counts["stream_events"] += 1
                yield b"id: %d\nevent: status\ndata: %s\n\n" % (status.seq, status_json(status, with_particles))
            elif self._clock() - last_output >= s.keepalive_s:
                last_output = self._clock()
                yield b": keepalive\n\n"

    # -- bookkeeping ---------------------------------------------------------------------------
    def _count(self, name: str) -> None:
        with self._lock:
            self.counts[name] += 1

    def _count_status(self, status: int) -> None:
        with self._lock:
            statuses = self.counts["statuses"]
            statuses[status] = statuses.get(status, 0) + 1


def _head_end(buf: bytearray) -> int:
    """Index just past the blank line ending the head, or -1."""
    ends = [i + len(sep) for sep in (b"\r\n\r\n", b"\n\n") for i in (buf.find(sep),) if i >= 0]
    return min(ends) if ends else -1


def _head(status: int, content_type: str, length: int | None, headers: Mapping[str, str]) -> bytes:
    lines = [f"HTTP/1.1 {status} {REASONS.get(status, 'Unknown')}", f"Server: {SERVER_NAME}",
             f"Content-Type: {content_type}", "X-Content-Type-Options: nosniff", "Connection: close"]
    if length is not None:
        lines.append(f"Content-Length: {length}")
    lines += [f"{k}: {v}" for k, v in headers.items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")


def _linger(sock: socket.socket, most_bytes: int = 262_144, most_s: float = 0.5) -> None:
    """After an error answer to a request not read to its end: stop sending, then read (and
    discard) what the client still sends, briefly, so that closing does not reset the
    connection before the client has read the answer."""
    try:
        sock.shutdown(socket.SHUT_WR)
        deadline = time.monotonic() + most_s
        while most_bytes > 0:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            sock.settimeout(remaining)
            data = sock.recv(min(65536, most_bytes))
            if not data:
                return
            most_bytes -= len(data)
    except OSError:
        pass


def _close(sock: socket.socket) -> None:
    try:
        sock.close()
    except OSError:
        pass


__all__ = ["SECTION", "SIM_TRUTH_PATH", "HttpError", "HttpSettings", "Request", "Response", "StatusHttpServer",
           "check_path", "json_response", "sim_truth_route", "status_json"]
