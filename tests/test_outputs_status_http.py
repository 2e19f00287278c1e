"""The JSON status server: /api/status, the SSE stream, /healthz, bounds, bad requests, shutdown."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time

import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.outputs.status_http import HttpError, HttpSettings, StatusHttpServer, check_path, json_safe
from seetree_appliance.runtime.status import StatusHub, example_status


@contextlib.contextmanager
def http_server(hub, clock=time.monotonic, **settings):
    server = StatusHttpServer(hub, HttpSettings(host="127.0.0.1", port=0, **settings), clock=clock).start()
    try:
        yield server
    finally:
        server.stop()


def request(server, raw: bytes, timeout_s: float = 5.0):
    """(status, headers, body) of one raw request; the server closes after each response."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=timeout_s) as sock:
        try:
            sock.sendall(raw)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server may answer and close before reading an oversized request
        data = b""
        while True:
            try:
                chunk = sock.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            data += chunk
    return parse_response(data)


def parse_response(data: bytes):
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ")[1])
    headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return status, headers, body


def get(server, path: str):
    return request(server, f"GET {path} HTTP/1.1\r\nHost: appliance\r\n\r\n".encode())


def test_status_is_the_latest_snapshot_as_json():
    hub = StatusHub()
    with http_server(hub) as server:
        status, headers, body = get(server, "/api/status")
        assert status == 503 and json.loads(body)["status"] == 503  # nothing published yet
        snap = example_status(42, sd_heading_rad=float("nan"))
        hub.publish(snap)
        status, headers, body = get(server, "/api/status")
        assert status == 200 and headers["content-type"].startswith("application/json")
        assert int(headers["content-length"]) == len(body)
        data = json.loads(body)
        assert data == json_safe(snap.as_dict())
        assert data["seq"] == 42 and data["converged"] is True and data["row"] == 7 and data["tree_id"] == 7042
        assert data["sd_heading_rad"] is None  # NaN is no JSON
        assert [s["name"] for s in data["sensors"]] == ["camera", "gnss", "imu", "wheel"]
        assert "particles_xyh" not in data
        hub.publish(example_status(43, particles_xyh=((1.0, 2.0, 0.5),)))
        _, _, body = get(server, "/api/status?particles=1")
        assert json.loads(body)["particles_xyh"] == [[1.0, 2.0, 0.5]]
        status, headers, body = request(server, b"HEAD /api/status HTTP/1.1\r\n\r\n")
        assert status == 200 and body == b"" and int(headers["content-length"]) > 0


def test_healthz_says_whether_snapshots_are_fresh():
    hub = StatusHub()
    offset = [0.0]
    with http_server(hub, clock=lambda: time.monotonic() + offset[0], stale_after_s=2.0) as server:
        status, _, body = get(server, "/healthz")
        assert status == 503 and json.loads(body)["ok"] is False
        hub.publish(example_status(1))
        status, _, body = get(server, "/healthz")
        health = json.loads(body)
        assert 0.0 <= health.pop("age_s") < 1.0  # since the publish (the server hears it from the hub)
        assert status == 200 and health == {"ok": True, "reason": "", "seq": 1, "state": "converged",
                                            "converged": True}
        offset[0] = 10.0  # ten seconds later, still seq 1
        status, _, body = get(server, "/healthz")
        assert status == 503 and "no new status" in json.loads(body)["reason"]


class Publisher:
    def __init__(self, hub, rate_hz):
        self.hub, self.period = hub, 1.0 / rate_hz
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        seq = 0
        while not self.stop_event.is_set():
            seq += 1
            self.hub.publish(example_status(seq))
            self.stop_event.wait(self.period)  # pacing the fake filter

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop_event.set()
        self.thread.join(2.0)


def open_stream(server) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
    sock.sendall(b"GET /api/stream HTTP/1.1\r\nHost: appliance\r\nAccept: text/event-stream\r\n\r\n")
    return sock


def read_events(sock, n: int, timeout_s: float = 5.0):
    """(response head, [(id, event, data)]) once n events arrived."""
    deadline = time.monotonic() + timeout_s
    buf = b""
    while buf.count(b"\n\n") < n + 1 and time.monotonic() < deadline:  # "retry:" + n events
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        chunk = sock.recv(65536)
        if not chunk:
            break
        buf += chunk
    head, _, body = buf.partition(b"\r\n\r\n")
    events = []
    for block in body.decode().split("\n\n"):
        fields = dict(line.split(": ", 1) for line in block.split("\n") if ": " in line and not line.startswith(":"))
        if "data" in fields:
            events.append((int(fields["id"]), fields["event"], json.loads(fields["data"])))
    return head, events


def test_the_stream_sends_successive_snapshots_as_server_sent_events():
    hub = StatusHub()
    with http_server(hub) as server, Publisher(hub, 20.0):
        sock = open_stream(server)
        try:
            head, events = read_events(sock, 4)
        finally:
            sock.close()
    assert head.startswith(b"HTTP/1.1 200") and b"text/event-stream" in head
    assert len(events) >= 4
    seqs = [e[0] for e in events]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert all(event == "status" and data["seq"] == seq for seq, event, data in events)


def test_the_stream_is_rate_limited_to_the_newest_snapshot():
    hub = StatusHub()
    with http_server(hub, stream_max_rate_hz=5.0) as server, Publisher(hub, 100.0):
        sock = open_stream(server)
        try:
            t0 = time.monotonic()
            _, events = read_events(sock, 4)
            elapsed = time.monotonic() - t0
        finally:
            sock.close()
    assert elapsed >= 0.5  # 4 events at most 5 per second: 0.6 s at least
    seqs = [e[0] for e in events]
    assert seqs[-1] - seqs[0] > len(seqs)  # snapshots were skipped, not queued


def test_a_stream_client_that_never_reads_does_not_slow_the_publisher_or_the_others():
    hub = StatusHub()
    with http_server(hub, write_timeout_s=0.5, stream_max_rate_hz=100.0) as server:
        sock = open_stream(server)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            t0 = time.monotonic()
            for seq in range(1, 2001):
                hub.publish(example_status(seq, message="x" * 2000))
            assert time.monotonic() - t0 < 2.0  # publish never waits for a client
            status, _, body = get(server, "/api/status")
            assert status == 200 and json.loads(body)["seq"] == 2000
        finally:
            sock.close()


def test_unknown_paths_are_404_json_and_other_methods_405():
    with http_server(StatusHub()) as server:
        status, headers, body = get(server, "/nope")
        assert status == 404 and headers["content-type"].startswith("application/json")
        assert json.loads(body) == {"error": "no such path: /nope", "status": 404}
        status, headers, _ = request(server, b"POST /api/status HTTP/1.1\r\nContent-Length: 2\r\n\r\n{}")
        assert status == 405 and headers["allow"] == "GET, HEAD"


@pytest.mark.parametrize("target", ["/../../etc/passwd", "/api/status/../../../etc/passwd",
                                    "/%2e%2e/%2e%2e/etc/passwd", "/api/%2E%2E/healthz", "/..%2f..%2fetc%2fpasswd",
                                    "/%00", "/api\\..\\..\\etc\\passwd", "/%ff%fe", "//etc/passwd",
                                    "http://evil/etc/passwd", "*", "/etc/passwd"])
def test_path_traversal_attempts_get_400_or_404(target):
    with http_server(StatusHub()) as server:
        status, _, body = get(server, target)
    assert status in (400, 404), (target, status)
    assert b"root:" not in body and json.loads(body)["status"] == status


def test_check_path():
    assert check_path("/api/status") == "/api/status"
    assert check_path("/static/a%20b.css") == "/static/a b.css"
    for bad in ("/a/../b", "/%2e%2e/x", "x", "/a\\b", "/%00"):
        with pytest.raises(HttpError) as info:
            check_path(bad)
        assert info.value.status == 400


def test_oversized_and_malformed_requests_are_rejected():
    with http_server(StatusHub(), max_request_line_bytes=512, max_header_bytes=2048, max_headers=10,
                     max_body_bytes=100) as server:
        assert get(server, "/" + "a" * 600)[0] == 414
        assert get(server, "/" + "a" * 100_000)[0] == 414
        assert request(server, b"GET / HTTP/1.1\r\nX-Big: " + b"b" * 4000 + b"\r\n\r\n")[0] == 431
        assert request(server, b"GET / HTTP/1.1\r\n" + b"X-A: 1\r\n" * 20 + b"\r\n")[0] == 431
        assert request(server, b"GET /api/status HTTP/1.1\r\nContent-Length: 100000\r\n\r\n" + b"x" * 1000)[0] == 413
        assert request(server, b"GET /api/status HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n")[0] == 501
        assert request(server, b"GET /api/status HTTP/1.1\r\nContent-Length: -1\r\n\r\n")[0] == 400
        for junk in (b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03\r\n\r\n", b"GET\r\n\r\n", b"GET / FTP/1.0\r\n\r\n",
                     b"get / HTTP/1.1\r\n\r\n", b"GET / HTTP/1.1\r\nno colon here\r\n\r\n",
                     b"GET /api/status?" + b"a=1&" * 50 + b" HTTP/1.1\r\n\r\n"):
            assert request(server, junk)[0] == 400, junk
        assert request(server, b"GET / HTTP/2.0\r\n\r\n")[0] == 505
        assert get(server, "/healthz")[0] == 503  # still serving
        assert server.stats()["errors"] == 0


def test_a_request_that_trickles_in_is_cut_off():
    with http_server(StatusHub(), request_timeout_s=0.3) as server:
        t0 = time.monotonic()
        status, _, _ = request(server, b"GET /api/status HTTP/1.1\r\nHost: x\r\n")  # never ends the head
        assert status == 408 and time.monotonic() - t0 < 2.0


def test_the_client_cap_answers_503_to_one_too_many():
    hub = StatusHub()
    hub.publish(example_status(1))
    with http_server(hub, max_clients=2) as server:
        streams = [open_stream(server) for _ in range(2)]
        try:
            for s in streams:
                read_events(s, 1)  # both are being served
            status, headers, body = get(server, "/api/status")
            assert status == 503 and headers["retry-after"] == "1" and json.loads(body)["error"] == "too many clients"
            assert server.stats()["rejected_busy"] == 1
        finally:
            for s in streams:
                s.close()


def test_stop_closes_streams_and_pending_requests_within_a_second():
    hub = StatusHub()
    hub.publish(example_status(1))
    server = StatusHttpServer(hub, HttpSettings(host="127.0.0.1", port=0)).start()
    stream = open_stream(server)
    read_events(stream, 1)
    pending = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
    pending.sendall(b"GET /api/st")  # half a request line
    t0 = time.monotonic()
    server.stop()
    server.stop()  # idempotent
    assert time.monotonic() - t0 < 1.0
    for sock in (stream, pending):
        sock.settimeout(1.0)
        try:
            while sock.recv(65536):
                pass
        except ConnectionResetError:
            pass
        sock.close()
    assert time.monotonic() - t0 < 1.5
    assert server.stats()["clients"] == 0
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", server.port), timeout=1.0)


def test_settings_defaults_and_validation():
    s = HttpSettings()
    assert s.port == 8080 and s.max_clients >= 100 and s.request_timeout_s > 0
    for kwargs, key in [(dict(port=-1), "port"), (dict(max_clients=0), "max_clients"),
                        (dict(request_timeout_s=float("inf")), "request_timeout_s"), (dict(host=" "), "host")]:
        with pytest.raises(ConfigError) as info:
            HttpSettings(**kwargs)
        assert info.value.section == "http_output" and info.value.key == key
    with pytest.raises(ConfigError, match="cfg.toml"):
        HttpSettings.from_mapping({"port": "80"}, "cfg.toml")


def test_a_port_in_use_is_a_device_error_naming_it():
    from seetree_appliance.errors import DeviceError

    with http_server(StatusHub()) as server:
        with pytest.raises(DeviceError, match=rf"status HTTP server 127.0.0.1:{server.port}: cannot listen"):
            StatusHttpServer(StatusHub(), HttpSettings(host="127.0.0.1", port=server.port)).start()


def test_routes_added_later_exact_and_by_prefix():
    from seetree_appliance.outputs.status_http import Response, json_response

    with http_server(StatusHub()) as server:
        server.add_route("/api/ping", lambda req: json_response({"pong": True}))
        server.add_route("/static/", lambda req: Response(200, req.path.encode(), "text/plain"), prefix=True)
        server.add_route("/static/img/", lambda req: Response(200, b"img:" + req.path.encode(), "text/plain"),
                         prefix=True)
        assert json.loads(get(server, "/api/ping")[2]) == {"pong": True}
        assert get(server, "/static/app%20v2.js")[2] == b"/static/app v2.js"
        assert get(server, "/static/img/a.png")[2] == b"img:/static/img/a.png"
        assert get(server, "/static/../api/status")[0] == 400
        assert get(server, "/static%2f..%2f..%2fetc%2fpasswd")[0] in (400, 404)
        with pytest.raises(ValueError):
            server.add_route("/static", lambda req: json_response({}), prefix=True)
