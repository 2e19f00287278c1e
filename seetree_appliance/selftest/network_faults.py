"""Network faults (issue #8) against the running appliance's NMEA and HTTP ports. docs/reliability.md
has what each one checks.

- `network_100_clients`: 100 TCP clients on the NMEA port and 100 on the HTTP port at once for
  `CLIENT_HOLD_S` (NMEA readers, /api/status, /api/stream, /healthz, /api/map). Each must be
  served (or refused cleanly: a 503 with Retry-After, an NMEA connection closed at once), and
  afterwards the servers hold no client and the process no more threads or file descriptors
  than before (`LEAK_SLACK`).
- `http_malformed`: oversized request lines, headers and bodies, garbage, NUL bytes, bad
  methods and versions, broken Content-Length, chunked bodies, half requests, slow-loris
  clients, and bad JSON to the controls (with the right token). Each gets its 4xx (501 for a
  chunked body and 505 for HTTP/2 are the standard answers), never a 500, within its limit;
  a normal request is answered meanwhile, and the rejected controls change nothing.
- `http_path_traversal`: "..", percent-encoded and double-encoded dots and slashes,
  backslashes, NUL, overlong UTF-8, absolute paths and URIs, dot files, and a symbolic link
  inside static/ to a file outside it: each 400 or 404, and no byte of a file outside static/
  in any answer.
- `control_without_token`: every POST route (the controls, the tuning page's and the test
  mode's) without a token is 401, with a wrong one 403, each with a body that would act; the
  filter's state (paused, odometry source, parameters, the filter itself, the command queue)
  is unchanged.
"""

from __future__ import annotations

import json
import os
import random
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from seetree_appliance.selftest.common import FaultContext, LiveScenario

CLIENTS = 100  # per port
CLIENT_HOLD_S = 2.0  # how long each NMEA reader and stream stays connected
LEAK_SLACK = {"threads": 2, "fds": 4}  # the appliance's own churn (a sensor reopening) within the check
SETTLE_LIMIT_S = 10.0  # servers back to their own clients within this after the clients closed
SLOWLORIS_CLIENTS = 10
SLOWLORIS_BYTE_S = 0.5  # a slow-loris client sends one header byte this often


# -- plumbing --------------------------------------------------------------------------------------------
def _server(ctx: FaultContext, name: str):
    for label, server in ctx.app.outputs:
        if label == name:
            return server
    raise RuntimeError(f"the appliance runs no {name}")


def _addr(server) -> tuple[str, int]:
    host, port = server.address[:2]
    return ("127.0.0.1" if host in ("0.0.0.0", "") else host), port


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def raw_request(addr: tuple[str, int], data: bytes | Callable[[socket.socket], None], timeout_s: float = 10.0
                ) -> tuple[int | None, dict[str, str], bytes, float]:
    """Send `data` (or let a function talk), read the answer until the server closes:
    (status or None when none came, headers, body, seconds)."""
    t0 = time.monotonic()
    with socket.create_connection(addr, timeout=timeout_s) as s:
        s.settimeout(timeout_s)
        try:
            if callable(data):
                data(s)
            else:
                s.sendall(data)
        except OSError:
            pass  # the server may close before a long request has all gone: its answer still counts
        chunks = []
        while True:
            try:
                chunk = s.recv(65536)
            except TimeoutError:
                break
            except OSError:
                break
            if not chunk:
                break
            chunks.append(chunk)
    took = time.monotonic() - t0
    raw = b"".join(chunks)
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = None
    if lines and lines[0].startswith("HTTP/1."):
        try:
            status = int(lines[0].split(" ")[1])
        except (IndexError, ValueError):
            status = None
    headers = {}
    for line in lines[1:]:
        k, sep, v = line.partition(":")
        if sep:
            headers[k.strip().lower()] = v.strip()
    return status, headers, body, took


def get(addr: tuple[str, int], target: str, headers: dict[str, str] | None = None, method: str = "GET",
        body: bytes = b"", timeout_s: float = 10.0) -> tuple[int | None, dict[str, str], bytes, float]:
    lines = [f"{method} {target} HTTP/1.1", "Host: fault-suite"] + [f"{k}: {v}" for k, v in (headers or {}).items()]
    if body or method == "POST":
        lines.append(f"Content-Length: {len(body)}")
    return raw_request(addr, ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body, timeout_s)


def filter_state(ctx: FaultContext) -> dict[str, Any]:
    """What a control would change."""
    owner = ctx.app.owner
    rec = ctx.app.recorder.stats()["messages"].get("filter") if ctx.app.recorder is not None else None
    return {"paused": owner.paused, "odometry": owner.configured_source, "params": dict(owner.param_overrides),
            "pf": id(owner.pf), "restarts": owner.restarts, "queued": owner.commands.qsize(), "events": rec}


def state_changed(before: dict[str, Any], after: dict[str, Any]) -> str | None:
    changed = [k for k in ("paused", "odometry", "params") if before[k] != after[k]]
    if after["queued"]:
        changed.append(f"{after['queued']} commands queued")
    if before["pf"] != after["pf"] and before["restarts"] == after["restarts"]:
        changed.append("the filter was replaced")  # (a lost-detector restart replaces it too, and counts)
    if before["events"] is not None and after["events"] is not None and \
            after["events"] - before["events"] > after["restarts"] - before["restarts"]:
        changed.append(f"{after['events'] - before['events']} filter events recorded")
    return f"the filter's state changed: {', '.join(changed)}" if changed else None


def _token(ctx: FaultContext) -> str:
    if ctx.app.display is None:
        raise RuntimeError("the appliance serves no display (no controls)")
    return ctx.app.display.ctx.auth.token


# -- 100 clients ------------------------------------------------------------------------------------------
def _nmea_client(addr: tuple[str, int], stop_at: float) -> str | None:
    """None when served (at least one well-formed GGA) or refused at once; else what went wrong."""
    try:
        with socket.create_connection(addr, timeout=10.0) as s:
            s.settimeout(1.0)
            data = b""
            while time.monotonic() < stop_at:
                try:
                    chunk = s.recv(4096)
                except TimeoutError:
                    continue
                if not chunk:
                    return None if not data else "closed while streaming"
                data += chunk
            ggas = [line for line in data.split(b"\r\n") if line[3:6] == b"GGA" and line.startswith(b"$")]
            return None if ggas else f"no GGA in {len(data)} bytes"
    except ConnectionRefusedError:
        return None
    except OSError as exc:
        return f"{type(exc).__name__}: {exc}"


def _http_client(addr: tuple[str, int], target: str, stop_at: float) -> str | None:
    try:
        if target.startswith("/api/stream"):
            def talk(s: socket.socket) -> None:
                s.sendall(f"GET {target} HTTP/1.1\r\nHost: fault-suite\r\n\r\n".encode())
                got = b""
                s.settimeout(1.0)
                while time.monotonic() < stop_at:
                    try:
                        chunk = s.recv(65536)
                    except TimeoutError:
                        continue
                    if not chunk:
                        break
                    got += chunk
                if b"event: status" not in got and not got.startswith(b"HTTP/1.1 503"):
                    raise RuntimeError(f"no status event on the stream ({got[:80]!r})")
                s.shutdown(socket.SHUT_RDWR)

            raw_request(addr, talk, timeout_s=CLIENT_HOLD_S + 10.0)
            return None
        status, headers, body, _ = get(addr, target, timeout_s=10.0)
        if status == 200 and body:
            return None
        if status == 503 and "retry-after" in headers:
            return None
        return f"{target}: {status} ({body[:80]!r})"
    except Exception as exc:  # noqa: BLE001 -- the client's failure is the finding
        return f"{target}: {type(exc).__name__}: {exc}"


def _clients_inject(ctx: FaultContext) -> None:
    nmea, http = _server(ctx, "NMEA server"), _server(ctx, "HTTP status")
    ctx.state["before"] = {"threads": threading.active_count(), "fds": open_fds(),
                           "nmea": nmea.stats()["clients"], "http": http.stats()["clients"]}
    stop_at = time.monotonic() + CLIENT_HOLD_S
    targets = ["/api/status"] * 40 + ["/api/stream"] * 30 + ["/healthz"] * 20 + ["/api/map"] * 10
    pool = ThreadPoolExecutor(2 * CLIENTS, thread_name_prefix="fault-client")
    futures = [pool.submit(_nmea_client, _addr(nmea), stop_at) for _ in range(CLIENTS)]
    futures += [pool.submit(_http_client, _addr(http), t, stop_at) for t in targets[:CLIENTS]]
    ctx.state["pool"], ctx.state["futures"] = pool, futures


def _clients_lift(ctx: FaultContext) -> None:
    pool = ctx.state.get("pool")
    if pool is not None:
        ctx.state["outcomes"] = [f.result() for f in ctx.state["futures"]]
        pool.shutdown(wait=True)


def _clients_verdict(ctx: FaultContext) -> str | None:
    nmea, http = _server(ctx, "NMEA server"), _server(ctx, "HTTP status")
    before = ctx.state["before"]
    outcomes = ctx.state.get("outcomes", [])
    failed = [o for o in outcomes if o]
    problems = []
    if failed:
        problems.append(f"{len(failed)} of {len(outcomes)} clients not served: {'; '.join(failed[:3])}")
    # The servers let go of every client, then nothing is left over in the process.
    nmea.wait_until(lambda s: s["clients"] <= before["nmea"], SETTLE_LIMIT_S)
    deadline = time.monotonic() + SETTLE_LIMIT_S
    while True:  # (the HTTP server has no wait; its client threads end as their sockets close)
        after = {"threads": threading.active_count(), "fds": open_fds(), "nmea": nmea.stats()["clients"],
                 "http": http.stats()["clients"]}
        settled = (after["nmea"] <= before["nmea"] and after["http"] <= before["http"]
                   and after["threads"] <= before["threads"] + LEAK_SLACK["threads"]
                   and after["fds"] <= before["fds"] + LEAK_SLACK["fds"])
        if settled or time.monotonic() > deadline:
            break
        ctx.stop.wait(0.05)
    if not settled:
        problems.append(f"left over after the clients closed: threads {before['threads']} -> {after['threads']}, "
                        f"fds {before['fds']} -> {after['fds']}, NMEA clients {after['nmea']}, "
                        f"HTTP clients {after['http']}")
    ctx.state["note"] = (f"{len(outcomes) - len(failed)} of {len(outcomes)} clients served; threads "
                         f"{before['threads']} -> {after['threads']}, fds {before['fds']} -> {after['fds']}")
    return "; ".join(problems) or None


# -- malformed HTTP -----------------------------------------------------------------------------------------
def _slowloris(s: socket.socket) -> None:
    s.sendall(b"GET /api/status HTTP/1.1\r\nHost: fault-suite\r\nX-Slow: ")
    for _ in range(60):  # 30 s at most: the server must cut it off long before
        try:
            s.sendall(b"a")
        except OSError:
            return
        time.sleep(SLOWLORIS_BYTE_S)  # the client's slowness is the fault being injected


def _half_body(s: socket.socket) -> None:
    s.sendall(b"POST /api/control/reset HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n0123456789")
    s.shutdown(socket.SHUT_WR)


def _half_head(s: socket.socket) -> None:
    s.sendall(b"GET /api/sta")
    s.shutdown(socket.SHUT_WR)


def _malformed_cases(token: str) -> list[tuple[str, bytes | Callable, set[int | None], float]]:
    """(label, request, the statuses allowed, seconds allowed)."""
    rng = random.Random(11)
    auth = f"X-SeeTree-Token: {token}\r\n"

    def post(path: str, body: bytes, extra: str = auth) -> bytes:
        return (f"POST {path} HTTP/1.1\r\nHost: x\r\n{extra}Content-Type: application/json\r\n"
                f"Content-Length: {len(body)}\r\n\r\n").encode() + body

    t = 3.0
    cases = [
        ("request line too long", b"GET /" + b"a" * 3000 + b" HTTP/1.1\r\n\r\n", {414}, t),
        ("request line without end", b"GET /" + b"a" * 10000, {414}, t),
        ("header too big", b"GET /api/status HTTP/1.1\r\nX-Big: " + b"b" * 9000 + b"\r\n\r\n", {431}, t),
        ("too many headers", b"GET /api/status HTTP/1.1\r\n" + b"X-A: b\r\n" * 100 + b"\r\n", {431}, t),
        ("body too big", post("/api/control/reset", b"{}").replace(b"Content-Length: 2", b"Content-Length: 100000"),
         {413}, t),
        ("Content-Length not a number", b"POST /api/control/reset HTTP/1.1\r\nContent-Length: abc\r\n\r\n", {400}, t),
        ("Content-Length negative", b"POST /api/control/reset HTTP/1.1\r\nContent-Length: -1\r\n\r\n", {400}, t),
        ("chunked body", b"POST /api/control/reset HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n", {501}, t),
        ("HTTP/2", b"GET /api/status HTTP/2.0\r\n\r\n", {505}, t),
        ("not HTTP", b"GET /api/status SPDY/3\r\n\r\n", {400}, t),
        ("garbage", bytes(rng.randrange(256) for _ in range(500)).replace(b"\n", b"") + b"\r\n\r\n", {400, 414}, t),
        ("NUL bytes", b"\x00" * 100 + b"\r\n\r\n", {400}, t),
        ("lower-case method", b"get /api/status HTTP/1.1\r\n\r\n", {400}, t),
        ("odd method", b"G@T /api/status HTTP/1.1\r\n\r\n", {400}, t),
        ("two-part request line", b"GET /api/status\r\n\r\n", {400}, t),
        ("non-ASCII request line", "GET /é HTTP/1.1\r\n\r\n".encode("latin-1"), {400}, t),
        ("header without colon", b"GET /api/status HTTP/1.1\r\nNoColonHere\r\n\r\n", {400}, t),
        ("header name with a space", b"GET /api/status HTTP/1.1\r\nX Bad: y\r\n\r\n", {400}, t),
        ("bad query", b"GET /api/status?%ff=1 HTTP/1.1\r\n\r\n", {400}, t),
        ("method not allowed", b"DELETE /api/status HTTP/1.1\r\n\r\n", {405}, t),
        ("GET on a control", b"GET /api/control/reset HTTP/1.1\r\n\r\n", {405}, t),
        ("half a body, then closed", _half_body, {None, 400, 408}, t),
        ("half a head, then closed", _half_head, {None, 400, 408}, t),
        # bad JSON to the controls, with the right token: 400, nothing applied
        ("control: not JSON", post("/api/control/start_area", b"{not json"), {400}, t),
        ("control: a list", post("/api/control/start_area", b"[]"), {400}, t),
        ("control: a string", post("/api/control/odometry", b'"wheel"'), {400}, t),
        ("control: wrong type", post("/api/control/odometry", b'{"source": 5}'), {400}, t),
        ("control: unknown source", post("/api/control/odometry", b'{"source": "warp"}'), {400}, t),
        ("control: missing fields", post("/api/control/start_area", b'{"centre_x_m": 1}'), {400}, t),
        ("control: text for a number", post("/api/control/start_area",
                                            b'{"centre_x_m": "a", "centre_y_m": 0, "width_m": 2, "height_m": 2}'),
         {400}, t),
        ("control: NaN", post("/api/control/start_area",
                              b'{"centre_x_m": NaN, "centre_y_m": 0, "width_m": 2, "height_m": 2}'), {400}, t),
        ("control: 1e999", post("/api/control/start_area",
                                b'{"centre_x_m": 1e999, "centre_y_m": 0, "width_m": 2, "height_m": 2}'), {400}, t),
        ("control: nested 2000 deep", post("/api/control/params", b"[" * 2000 + b"]" * 2000), {400}, t),
        ("control: not UTF-8", post("/api/control/params", b'{"trunk.range_sd_m": "\xff\xfe"}'), {400}, t),
        ("control: unknown parameter", post("/api/control/params", b'{"no.such": 1}'), {400}, t),
        ("control: parameter of the wrong type", post("/api/control/params", b'{"trunk.range_sd_m": "x"}'), {400}, t),
        ("control: parameter out of range", post("/api/control/params", b'{"trunk.range_sd_m": -5}'), {400}, t),
        ("control: empty parameters", post("/api/control/params", b"{}"), {400}, t),
    ]
    return cases


def _malformed_inject(ctx: FaultContext) -> None:
    http = _server(ctx, "HTTP status")
    addr = _addr(http)
    ctx.state["state_before"] = filter_state(ctx)
    ctx.state["http_before"] = http.stats()
    limit = http.settings.request_timeout_s + 2.0
    pool = ThreadPoolExecutor(SLOWLORIS_CLIENTS, thread_name_prefix="fault-slowloris")
    slow = [pool.submit(raw_request, addr, _slowloris, limit + 5.0) for _ in range(SLOWLORIS_CLIENTS)]
    results = []
    for label, request, allowed, limit_s in _malformed_cases(_token(ctx)):
        try:
            status, _, body, took = raw_request(addr, request, timeout_s=limit_s + 5.0)
        except OSError as exc:
            results.append((label, None, f"{type(exc).__name__}: {exc}", 0.0, allowed, limit_s))
            continue
        results.append((label, status, body[:120].decode("utf-8", "replace"), took, allowed, limit_s))
    # Meanwhile the slow-loris clients still hold their connections: a normal request is answered.
    status, _, _, took = get(addr, "/api/status", timeout_s=5.0)
    results.append(("a normal request beside the slow-loris clients", status, "", took, {200}, 1.0))
    for f in slow:
        status, _, body, took = f.result()
        results.append(("slow loris", status, body[:80].decode("utf-8", "replace"), took, {408}, limit))
    pool.shutdown(wait=True)
    ctx.state["results"] = results


def _malformed_verdict(ctx: FaultContext) -> str | None:
    http = _server(ctx, "HTTP status")
    results = ctx.state.get("results", [])
    problems = [f"{label}: {status} in {took:.1f} s (want {sorted(map(str, allowed))} within {limit_s:g} s; {body!r})"
                for label, status, body, took, allowed, limit_s in results
                if status not in allowed or took > limit_s]
    answered = len(results) - len(problems)
    before, after = ctx.state["http_before"], http.stats()
    errors_500 = after["statuses"].get(500, 0) - before["statuses"].get(500, 0)
    if errors_500 or after["errors"] > before["errors"]:
        problems.append(f"{errors_500} answers 500, {after['errors'] - before['errors']} server errors")
    why = state_changed(ctx.state["state_before"], filter_state(ctx))
    if why:
        problems.append(why)
    ctx.state["note"] = f"{len(results)} requests: {answered} answered as they should, no 500"
    return "; ".join(problems) or None


# -- path traversal -------------------------------------------------------------------------------------------
TRAVERSALS = (
    "/static/../config.py", "/static/..%2fconfig.py", "/static/%2e%2e/config.py", "/static/%2E%2E%2Fconfig.py",
    "/static/%252e%252e%252fconfig.py", "/static/....//config.py", "/static//etc/passwd", "/static/%2fetc%2fpasswd",
    "/static/..\\..\\config.py", "/static/%5c..%5cconfig.py", "/static/%00live.html", "/static/live.html%00.png",
    "/static/.hidden", "/static/./live.html", "/static/%c0%ae%c0%ae/config.py", "/static/live.html/..",
    "/static/", "/static/../../../../etc/passwd", "/%2e%2e/%2e%2e/etc/passwd", "//etc/passwd",
    "http://localhost/static/../../etc/passwd", "/static/%2e%2e%5c%2e%2e%5cetc%5cpasswd",
    "/static/" + "../" * 30 + "etc/passwd", "/static/~root/.ssh/id_rsa", "/static/live.html#/../../config.py",
)
# Dots in the query or fragment are not in the path: these serve live.html itself, nothing else.
BENIGN = ("/static/live.html?../../config.py", "/static/live.html?f=%2e%2e%2fconfig.py")


def _traversal_inject(ctx: FaultContext) -> None:
    from seetree_appliance.display.web import STATIC_DIR

    http = _server(ctx, "HTTP status")
    addr = _addr(http)
    secret = ctx.tmp / "outside-static.txt"
    marker = f"seetree-fault-secret-{random.Random().getrandbits(64):x}"
    secret.write_text(marker + "\n")
    targets = list(TRAVERSALS)
    link = STATIC_DIR / f"fault-link-{os.getpid()}.txt"
    try:
        link.symlink_to(secret)
        ctx.state["link"] = link
        targets.append("/static/" + link.name)
    except OSError as exc:  # a read-only install: the other targets still run
        ctx.state["link_note"] = f"no symlink case (cannot write {STATIC_DIR}: {exc.strerror or exc})"
    results = []
    for target in targets:
        status, _, body, took = raw_request(addr, f"GET {target} HTTP/1.1\r\nHost: x\r\n\r\n".encode("latin-1"), 5.0)
        results.append((target, status, body, took))
    live = (STATIC_DIR / "live.html").read_bytes()
    benign = []
    for target in ("/static/live.html",) + BENIGN:
        status, _, body, _ = get(addr, target, timeout_s=5.0)
        benign.append((target, status, body == live))
    ctx.state.update(results=results, marker=marker, benign=benign)


def _traversal_lift(ctx: FaultContext) -> None:
    link = ctx.state.get("link")
    if link is not None:
        try:
            Path(link).unlink()
        except OSError:
            pass


def _traversal_verdict(ctx: FaultContext) -> str | None:
    from seetree_appliance.display.web import STATIC_DIR

    config_text = (STATIC_DIR.parent.parent / "config.py").read_bytes()[:200]
    problems = []
    for target, status, body, _ in ctx.state.get("results", []):
        leaked = (ctx.state["marker"].encode() in body or b"root:" in body or config_text[:60] in body)
        if status not in (400, 404) or leaked:
            problems.append(f"{target}: {status}{' and a file from outside static/' if leaked else ''}")
    for target, status, same in ctx.state.get("benign", []):
        if status != 200 or not same:
            problems.append(f"{target}: {status}{'' if same else ', not live.html'} (want live.html itself)")
    n = len(ctx.state.get("results", []))
    ctx.state["note"] = f"{n} traversal targets, each 400 or 404" + \
        (f"; {ctx.state['link_note']}" if ctx.state.get("link_note") else " (a symlink among them)")
    return "; ".join(problems) or None


# -- controls without the token -------------------------------------------------------------------------------
def _acting_body(path: str, ctx: FaultContext) -> bytes:
    """A body that would act if the request were let through."""
    x0, y0, x1, y1 = ctx.app.map.bounds_m()
    bodies = {
        "/api/control/start_area": {"centre_x_m": (x0 + x1) / 2, "centre_y_m": (y0 + y1) / 2, "width_m": 10.0,
                                    "height_m": 10.0},
        "/api/control/odometry": {"source": "wheel"},
        "/api/control/params": {"trunk.range_sd_m": 0.3},
        "/api/tuning/load": {"path": str(ctx.tmp)},
        "/api/tuning/params": {"params": {}},
        "/api/tuning/save": {},
    }
    return json.dumps(bodies.get(path, {})).encode()


def _token_inject(ctx: FaultContext) -> None:
    http = _server(ctx, "HTTP status")
    addr = _addr(http)
    token = _token(ctx)
    posts = sorted(p for p, methods in http.routes().items() if "POST" in methods)
    ctx.state["state_before"] = filter_state(ctx)
    ctx.state["side_before"] = [get(addr, p)[2] for p in ("/api/test/status", "/api/tuning/run")]
    ways = [("no token", {}, 401), ("an empty token", {"X-SeeTree-Token": ""}, 401),
            ("a wrong token", {"X-SeeTree-Token": "wrong-" + token[:3]}, 403),
            ("a wrong bearer token", {"Authorization": "Bearer x" + token}, 403),
            ("the token in another case", {"X-SeeTree-Token": token.swapcase()}, 403)]
    results = []
    for path in posts:
        body = _acting_body(path, ctx)
        for label, headers, want in ways:
            if label == "the token in another case" and token.swapcase() == token:
                continue
            status, _, answer, _ = get(addr, path, {"Content-Type": "application/json", **headers}, "POST", body, 5.0)
            results.append((path, label, status, want, answer[:100]))
    ctx.state.update(results=results, posts=posts)


def _token_verdict(ctx: FaultContext) -> str | None:
    http = _server(ctx, "HTTP status")
    addr = _addr(http)
    problems = [f"POST {path} with {label}: {status}, want {want} ({answer!r})"
                for path, label, status, want, answer in ctx.state.get("results", []) if status != want]
    expected = {"/api/auth/check", "/api/control/reset", "/api/control/stop", "/api/control/start",
                "/api/control/start_area", "/api/control/odometry", "/api/control/params"}
    missing = expected - set(ctx.state.get("posts", []))
    if missing:
        problems.append(f"control routes not served: {sorted(missing)}")
    why = state_changed(ctx.state["state_before"], filter_state(ctx))
    if why:
        problems.append(why)

    def state_of(raw: bytes) -> Any:
        try:
            return json.loads(raw).get("state")
        except (ValueError, AttributeError):
            return raw[:60]

    side_after = [get(addr, p)[2] for p in ("/api/test/status", "/api/tuning/run")]
    for name, b, a in zip(("test mode", "tuning run"), ctx.state["side_before"], side_after):
        if state_of(b) != state_of(a):
            problems.append(f"the {name} changed from {state_of(b)} to {state_of(a)}")
    posts, results = ctx.state.get("posts", []), ctx.state.get("results", [])
    ctx.state["note"] = (f"{len(posts)} POST routes x {len(results) // max(1, len(posts))} ways without the right "
                         f"token: {len(results) - len([p for p in problems if p.startswith('POST')])} of "
                         f"{len(results)} refused as they should")
    return "; ".join(problems) or None


SCENARIOS: dict[str, LiveScenario] = {s.name: s for s in (
    LiveScenario("network_100_clients",
                 f"{CLIENTS} TCP clients on the NMEA port and {CLIENTS} on the HTTP port at once",
                 CLIENT_HOLD_S, _clients_inject, _clients_lift, _clients_verdict, category="network"),
    LiveScenario("http_malformed", "oversized, garbage, slow-loris and half requests, and bad JSON to the controls",
                 0.0, _malformed_inject, verdict=_malformed_verdict, category="network"),
    LiveScenario("http_path_traversal", "../, encoded dots and slashes, absolute paths and a symlink on /static/",
                 0.0, _traversal_inject, _traversal_lift, _traversal_verdict, category="network"),
    LiveScenario("control_without_token", "every POST route without the pairing token, or with a wrong one",
                 0.0, _token_inject, verdict=_token_verdict, category="network"),
)}
