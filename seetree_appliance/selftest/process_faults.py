"""Process faults (issue #8): the filter loop hangs, SIGTERM, kill -9 while recording, and a
restart that resumes from the checkpoint. docs/reliability.md has what each one checks.

Each scenario runs `python -m seetree_appliance.cli run --config CFG` as a child process on the
fault suite's simulated config (`common.sim_config_text`), with a stand-in for systemd's notify
socket (`selftest/notify.py`: READY=1, STATUS=, WATCHDOG=1) and the simulated truth read over
the status HTTP port (`/api/sim/truth`, served only with simulated devices). Two processes serve
all four scenarios, in this order:

    A: run, converge, a checkpoint and closed segments on disk  -> kill -9        (process_kill_9)
    B: restart on A's recording and checkpoint, the simulated vehicle carrying on from where it
       was at the kill ([simulation] start_s)                   -> localized      (process_restart_from_checkpoint)
       the loop hangs (SEETREE_FAULT_HANG_LOOP_AFTER_S)          -> no more pings  (process_loop_hang)
       SIGTERM                                                  -> clean exit 0   (process_sigterm)

The sequence runs once per suite (whichever of the four is asked for first) and each scenario
returns its part of it.
"""

from __future__ import annotations

import http.client
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from seetree_appliance.selftest.common import (
    BASELINE_LIMIT_S,
    GOOD_SNAPSHOTS,
    SUCCESS_RADIUS_M,
    FaultContext,
    ScenarioResult,
    StandaloneScenario,
    sim_config_text,
)
from seetree_appliance.selftest.notify import NotifySocket

WATCHDOG_USEC = 2_000_000  # WatchdogSec=2 s: a ping every second while healthy
SEGMENT_S = 4.0  # short segments, so that several are closed before the kill
READY_LIMIT_S = 90.0  # start-up (imports, the simulated world, the filter's view table) on a loaded machine
RESTART_LIMIT_S = 45.0  # from the restart (process start) to localized within SUCCESS_RADIUS_M
HANG_AFTER_S = 22.0  # process B's loop hangs this long after its devices start (localized by then)
SIGTERM_LIMIT_S = 5.0  # a clean exit within this
POLL_S = 0.05  # how often /api/sim/truth is read (the filter publishes about 15 times a second)
LOOP_STALE_S = 3.0  # [watchdog] loop_stale_s (the default)
WATCHDOG_TICK_S = 0.25  # runtime/watchdog.py TICK_MAX_S: how often health is evaluated
FRAME_SLACK_S = 0.5  # the loop may stamp its heartbeat once more after its last snapshot (a frame wait)
NMEA_STALE_S = 1.0  # [nmea_output] stale_after_s (the default): no-fix sentences after this
KILL_AT_GAP = 0.9  # the kill comes at this fraction of the gap between checkpoint writes after the last
IMU_RECORDED_HZ = 50.0  # half the simulated IMU's 100 Hz: the recorder went on while the loop hung
KILL_LOSS_S = 1.0 + 1.0  # [recording] flush_s (what kill -9 may lose) plus a second for the writer's queue

SCENARIO_NAMES = ("process_loop_hang", "process_sigterm", "process_kill_9", "process_restart_from_checkpoint")


# -- the child process ---------------------------------------------------------------------------------
class ApplianceProcess:
    """`seetree run --config CFG --quiet` as a child, its stdout and stderr (the plain log) read by a
    thread into `lines`; `wait_line` waits on them with a timeout."""

    def __init__(self, config: Path, notify: NotifySocket, *, cwd: Path, env: dict[str, str] | None = None) -> None:
        self.config = config
        self.cwd = cwd
        # Only the faults asked for: none inherited from the suite's own environment.
        base = {k: v for k, v in os.environ.items() if not k.startswith("SEETREE_FAULT_")}
        self.env = notify.child_env(watchdog_usec=WATCHDOG_USEC, base=base, **(env or {}))
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        self.proc: subprocess.Popen | None = None
        self.started_s = 0.0
        self._reader: threading.Thread | None = None

    def start(self) -> "ApplianceProcess":
        self.started_s = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "seetree_appliance.cli", "run", "--config",
                                      str(self.config), "--quiet"], cwd=self.cwd, env=self.env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     errors="replace", bufsize=1)
        self._reader = threading.Thread(target=self._read, name="fault-child-output", daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                if len(self.lines) > 20000:  # a stats line a second: keep the start and the latest
                    del self.lines[200:10000]
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait_line(self, pattern: str, timeout_s: float, *, after: float = 0.0) -> re.Match | None:
        """The first output line (arrived after `after`) matching `pattern`, or None on timeout
        or when the process has ended without it."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for t, line in self.lines:
                    if t > after:
                        m = rx.search(line)
                        if m:
                            return m
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc is not None and self.proc.poll() is not None
                                 and (self._reader is None or not self._reader.is_alive())):
                    return None
                self._cond.wait(min(left, 0.5))

    def text(self) -> str:
        with self._cond:
            return "\n".join(line for _, line in self.lines)

    def tail(self, n: int = 8) -> str:
        with self._cond:
            return " | ".join(line for _, line in self.lines[-n:])

    def close(self) -> None:
        """Kill it if it still runs (the scenario failed part-way) and reap it."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        if self._reader is not None:
            self._reader.join(2.0)


def http_get(url: str, timeout_s: float = 2.0) -> tuple[int, bytes]:
    """(status, body) of a GET; status 0 when nothing answered."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()
    except (OSError, ValueError, http.client.HTTPException):  # refused, reset, cut short (a killed child)
        return 0, b""


class TruthPoller:
    """Reads /api/sim/truth every POLL_S in a thread: per distinct snapshot, (time read, seq, its
    publish time, converged, error against the simulated truth, drive time)."""

    def __init__(self, base_url: str) -> None:
        self.url = base_url + "/api/sim/truth"
        self.rows: list[tuple[float, int, float, bool, float | None, float | None]] = []
        self.last: dict[str, Any] | None = None
        self.failures = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-truth-poller", daemon=True)

    def start(self) -> "TruthPoller":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(3.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            status, body = http_get(self.url, 1.0)
            now = time.monotonic()
            try:
                data = json.loads(body) if status == 200 else None
            except ValueError:
                data = None
            with self._cond:
                if data is None:
                    self.failures += 1
                else:
                    self.last = data
                    seq = data.get("seq")
                    if seq is not None and (not self.rows or seq != self.rows[-1][1]):
                        self.rows.append((now, int(seq), float(data["snapshot_monotonic_s"]), bool(data["converged"]),
                                          data.get("error_m"), data.get("snapshot_drive_time_s")))
                self._cond.notify_all()
            self._stop.wait(POLL_S)  # the sampling period of the poll, not a synchronisation

    def wait(self, predicate, timeout_s: float) -> bool:
        """Wait until `predicate(self)` holds, checked after every poll; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self):
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return False
                self._cond.wait(min(left, 0.5))
            return True

    def good_since(self, t_s: float, n: int = GOOD_SNAPSHOTS) -> bool:
        """The last `n` snapshots read after `t_s` are all converged within the radius."""
        rows = [r for r in self.rows[-n:] if r[0] >= t_s]
        return len(rows) >= n and all(r[3] and r[4] is not None and r[4] <= SUCCESS_RADIUS_M for r in rows)

    def since(self, t_s: float) -> list[tuple]:
        with self._cond:
            return [r for r in self.rows if r[0] >= t_s]


class NmeaListener:
    """A client of the NMEA port: every GGA's arrival time and fix quality."""

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.create_connection((host, port), timeout=5.0)
        self.sock.settimeout(0.5)
        self.gga: list[tuple[float, int]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-nmea-listener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buf += data
            *lines, buf = buf.split(b"\n")
            now = time.monotonic()
            for line in lines:
                parts = line.strip().split(b",")
                if len(parts) > 6 and parts[0].endswith(b"GGA"):
                    with self._lock:
                        self.gga.append((now, int(parts[6]) if parts[6].isdigit() else -1))

    def after(self, t_s: float) -> list[tuple[float, int]]:
        with self._lock:
            return [g for g in self.gga if g[0] > t_s]

    def close(self) -> None:
        self._stop.set()
        try:
            self.sock.close()
        except OSError:
            pass
        self._thread.join(2.0)


# -- the sequence -------------------------------------------------------------------------------------
@dataclass
class _Run:
    """What the sequence found, for the four scenarios to judge."""

    results: dict[str, ScenarioResult] = field(default_factory=dict)
    hang_last_snapshot_s: float = math.nan  # monotonic: the hung loop's last snapshot


_RUNS: dict[str, _Run] = {}  # per suite (its temporary directory): the sequence runs once


def _config_text(tmp: Path, extra_simulation: str = "") -> str:
    text = sim_config_text(None, tmp, extra=f"[watchdog]\nloop_stale_s = {LOOP_STALE_S}\n")
    text = re.sub(r'(?m)^console = "off"', 'console = "plain"', text)  # the log on stderr, read by the suite
    text = re.sub(r"(?m)^(\[recording\]\n)", rf"\1segment_s = {SEGMENT_S}\n", text)
    if extra_simulation:
        text = re.sub(r"(?m)^(\[simulation\]\n)", rf"\1{extra_simulation}\n", text)
    return text


def _paths(config_text: str) -> tuple[Path, Path]:
    """(recording directory, checkpoint file) of a config."""
    doc = tomllib.loads(config_text)
    return Path(doc["recording"]["directory"]), Path(doc["checkpoint"]["path"])


def _checkpoint(path: Path) -> tuple[dict | None, str]:
    """The checkpoint document and its pose if it parses, else None and why."""
    from seetree_appliance.runtime.checkpoint import parse_checkpoint

    try:
        text = path.read_text(encoding="utf-8")
        _ident, pose = parse_checkpoint(text)
    except (OSError, ValueError, TypeError, UnicodeDecodeError) as exc:
        return None, f"{path.name}: {exc}"
    return {"pose": pose}, ""


def _segments(directory: Path) -> list:
    from seetree_appliance.runtime.recording_reader import list_segments

    try:
        return list_segments(directory)
    except OSError:
        return []


def _read_segment(path: Path, kinds: tuple[str, ...] | None = None) -> tuple[dict, int, int | None, list[int]]:
    """(report, samples, last log time ns, log times of the IMU samples) of one segment or directory."""
    from seetree_appliance.runtime.recording_reader import read_recording

    reader = read_recording(path, kinds=kinds)
    n, last, imu = 0, None, []
    for rec in reader.records():
        n += 1
        last = rec.log_time_ns if last is None else max(last, rec.log_time_ns)
        if rec.kind == "imu":
            imu.append(rec.log_time_ns)
    return reader.report(), n, last, imu


def _launch(ctx: FaultContext, ns: NotifySocket, config: Path, env: dict[str, str] | None = None
            ) -> tuple[ApplianceProcess, str, tuple[str, int], float]:
    """Start the child and wait for READY=1: (process, HTTP base URL, NMEA address, READY time)."""
    proc = ApplianceProcess(config, ns, cwd=ctx.tmp, env=env).start()
    try:
        ready = ns.wait_for("READY", "1", timeout_s=READY_LIMIT_S, after=proc.started_s,
                            where=lambda m: m.pid == proc.pid)
    except AssertionError:
        proc.close()
        raise RuntimeError(f"no READY=1 within {READY_LIMIT_S:g} s (exit code {proc.proc.returncode}): "
                           f"{proc.tail(12)}") from None
    http = proc.wait_line(r"HTTP status on ([\d.]+):(\d+)", 5.0)
    nmea = proc.wait_line(r"NMEA server on ([\d.]+):(\d+)", 5.0)
    if http is None or nmea is None:
        raise RuntimeError(f"the appliance did not say its ports: {proc.tail()}")
    return proc, f"http://{http.group(1)}:{http.group(2)}", (nmea.group(1), int(nmea.group(2))), ready.t


def _fail_all(run: _Run, why: str, names=SCENARIO_NAMES) -> None:
    for name in names:
        run.results.setdefault(name, ScenarioResult(name, False, False, False, math.inf, why))


def _sequence(ctx: FaultContext) -> _Run:
    run = _Run()
    work = ctx.tmp / "process"
    work.mkdir(parents=True, exist_ok=True)
    text_a = _config_text(work)
    rec_dir, ckpt = _paths(text_a)
    cfg_a = work / "run-a.toml"
    cfg_a.write_text(text_a)
    with NotifySocket() as ns:
        # -- A: run, converge, checkpoint, closed segments; kill -9 ------------------------------
        a = poller = None
        try:
            ctx.emit("  process A: start, converge, checkpoint, then kill -9")
            a, url_a, _nmea_a, _ready_a = _launch(ctx, ns, cfg_a)
            poller = TruthPoller(url_a).start()
            t0 = time.monotonic()
            if not poller.wait(lambda p: p.good_since(t0), BASELINE_LIMIT_S):
                raise RuntimeError(f"process A was not localized within {BASELINE_LIMIT_S:g} s "
                                   f"(last: {poller.last}); {a.tail()}")

            writes: list[float] = []  # A's checkpoint writes (monotonic), as seen on disk

            def ready_to_kill(_p) -> bool:
                doc, _ = _checkpoint(ckpt) if ckpt.exists() else (None, "")
                if doc is not None and doc["pose"].converged and (doc["pose"].monotonic_s or 0) > a.started_s \
                        and (not writes or doc["pose"].monotonic_s != writes[-1]):
                    writes.append(doc["pose"].monotonic_s)
                return len(writes) >= 2 and len([s for s in _segments(rec_dir) if not s.partial]) >= 2

            if not poller.wait(ready_to_kill, 40.0):
                raise RuntimeError("process A wrote no two converged checkpoints and two closed segments within 40 s")
            # The worst moment for the restart: just before the next checkpoint write is due (as far
            # as the last two writes tell), so that the vehicle is as far past the saved pose as it
            # gets while the appliance runs.
            poller.wait(lambda p: ready_to_kill(p) is not None and
                        time.monotonic() >= writes[-1] + KILL_AT_GAP * (writes[-1] - writes[-2]), 10.0)
            checkpoint_age = time.monotonic() - writes[-1]
            # Kill it now, mid-segment: the drive time of the kill is where the vehicle carries on from.
            status, body = http_get(url_a + "/api/sim/truth")
            truth = json.loads(body) if status == 200 else None
            os.kill(a.pid, signal.SIGKILL)
            t_kill, wall_kill = time.monotonic(), time.time()
            a.proc.wait(5.0)
            if truth is None or truth.get("drive_time_s") is None:
                raise RuntimeError("no drive time from /api/sim/truth just before the kill")
            drive_kill = float(truth["drive_time_s"]) + (t_kill - float(truth["monotonic_s"]))
        except Exception as exc:  # noqa: BLE001 -- a failed step is the scenarios' result
            _fail_all(run, f"process A: {exc}")
            return run
        finally:
            if poller is not None:
                poller.stop()
            if a is not None:
                a.close()
        ctx.emit(f"  killed at drive time {drive_kill:.1f} s, the checkpoint {checkpoint_age:.1f} s old")
        cut = _judge_kill(run, rec_dir, ckpt, wall_kill, drive_kill, checkpoint_age)

        # -- B: restart from the checkpoint, the vehicle carrying on; then the hang; then SIGTERM ----
        text_b = _config_text(work, extra_simulation=f"start_s = {drive_kill:.3f}")
        cfg_b = work / "run-b.toml"
        cfg_b.write_text(text_b)
        b = poller = nmea = None
        try:
            ctx.emit("  process B: restart from the checkpoint, localize, hang, SIGTERM")
            t_restart = time.monotonic()
            b, url_b, nmea_addr, _ready_b = _launch(ctx, ns, cfg_b,
                                                    env={"SEETREE_FAULT_HANG_LOOP_AFTER_S": str(HANG_AFTER_S)})
            poller = TruthPoller(url_b).start()
            _judge_restart(run, ctx, b, poller, rec_dir, cut, t_restart, drive_kill)
            nmea = NmeaListener(*nmea_addr)
            _judge_hang(run, ns, b, poller, nmea, url_b)
            _judge_sigterm(run, ns, b, rec_dir, ckpt, t_restart)
        except Exception as exc:  # noqa: BLE001
            _fail_all(run, f"process B: {exc}")
        finally:
            for part in (nmea, poller):
                if part is not None:
                    part.close() if isinstance(part, NmeaListener) else part.stop()
            if b is not None:
                b.close()
    return run


def _judge_kill(run: _Run, rec_dir: Path, ckpt: Path, wall_kill: float, drive_kill: float,
                checkpoint_age_s: float) -> tuple[int, int]:
    """process_kill_9: what A left on disk. Returns the cut segment's number and sample count."""
    problems, lost = [], []
    segs = _segments(rec_dir)
    closed = [s for s in segs if not s.partial]
    parts = [s for s in segs if s.partial]
    seqs = [s.seq for s in segs]
    if not seqs or seqs != list(range(seqs[0], seqs[0] + len(seqs))):
        lost.append(f"segment numbers not contiguous: {seqs}")
    newest_ns = None  # the newest sample anywhere in the recording
    for s in closed:
        try:
            report, n, last_ns, _ = _read_segment(s.path, ("gnss", "imu", "odometry", "status"))
        except Exception as exc:  # noqa: BLE001 -- a DataError is the finding
            problems.append(f"{s.path.name} does not read: {exc}")
            continue
        if not report["complete"] or n == 0:
            problems.append(f"closed segment {s.path.name} incomplete ({report['problems']})")
        if last_ns is not None:
            newest_ns = max(newest_ns or 0, last_ns)
    part_samples = 0
    if len(parts) != 1:
        problems.append(f"{len(parts)} open (.part) segments after the kill, expected the one being written")
    for s in parts:
        try:
            _report, part_samples, last_ns, _ = _read_segment(s.path)
        except Exception as exc:  # noqa: BLE001
            problems.append(f"the cut segment {s.path.name} does not read: {exc}")
            continue
        if last_ns is not None:  # (a segment opened less than flush_s before the kill holds nothing yet)
            newest_ns = max(newest_ns or 0, last_ns)
    gap = math.inf if newest_ns is None else wall_kill - newest_ns / 1e9
    if gap > KILL_LOSS_S:
        lost.append(f"the newest recorded sample is {gap:.2f} s older than the kill (at most {KILL_LOSS_S:g} s "
                    "may be lost)")
    doc, why = _checkpoint(ckpt)
    if doc is None:
        problems.append(f"the checkpoint does not read after kill -9: {why}")
    kept = doc is not None and doc["pose"].converged
    detail = (f"{len(closed)} closed segments complete, the cut one read up to its last chunk "
              f"({part_samples} samples); the newest sample {gap:.2f} s before the kill; checkpoint "
              f"{'converged' if kept else 'unusable'}, {checkpoint_age_s:.1f} s old at the kill; killed at "
              f"drive time {drive_kill:.1f} s")
    run.results["process_kill_9"] = ScenarioResult("process_kill_9", not problems, kept, bool(lost), 0.0,
                                                   "; ".join(problems + lost) or detail)
    return (parts[0].seq if parts else -1), part_samples


def _judge_restart(run: _Run, ctx: FaultContext, b: ApplianceProcess, poller: TruthPoller, rec_dir: Path,
                   cut: tuple[int, int], t_restart: float, drive_kill: float) -> None:
    problems, lost = [], []
    started = b.wait_line(r"filter initialised from (\w+)", RESTART_LIMIT_S)
    source = started.group(1) if started else "nothing"
    if source != "checkpoint":
        problems.append(f"the restart started from {source}, not the checkpoint")
    good = poller.wait(lambda p: p.good_since(t_restart), max(1.0, RESTART_LIMIT_S - (time.monotonic() - t_restart)))
    t_good = time.monotonic()
    rows = poller.since(t_restart)
    errors = [r[4] for r in rows if r[3] and r[4] is not None]
    worst = max(errors) if errors else 0.0
    off = [e for e in errors if e > SUCCESS_RADIUS_M]
    first_drive = next((r[5] for r in rows if r[5] is not None), None)
    if first_drive is None or not drive_kill - 0.5 <= first_drive <= drive_kill + (t_good - t_restart):
        problems.append(f"the simulated vehicle did not carry on from the kill (drive time {first_drive} s, "
                        f"killed at {drive_kill:.1f} s)")
    if not good:
        problems.append(f"not localized within {SUCCESS_RADIUS_M} m within {RESTART_LIMIT_S:g} s of the restart")
    relost = b.wait_line(r"lost \(", 0.0, after=t_restart)
    # The recorder turned A's cut segment into a closed one holding every sample it had.
    cut_seq, part_samples = cut
    closed = [s for s in _segments(rec_dir) if s.seq == cut_seq and not s.partial]
    if not closed:
        if part_samples:  # (an empty one is deleted)
            lost.append(f"A's cut segment {cut_seq} was not recovered into a closed one")
    else:
        try:
            report, n, _, _ = _read_segment(closed[0].path)
            if not report["complete"] or n < part_samples:
                lost.append(f"the recovered segment holds {n} samples, the cut one held {part_samples}")
        except Exception as exc:  # noqa: BLE001
            lost.append(f"the recovered segment does not read: {exc}")
    recovery = t_good - t_restart if good else math.inf
    if not problems:
        ctx.emit(f"  localized {recovery:.1f} s after the restart")
    run.results["process_restart_from_checkpoint"] = ScenarioResult(
        "process_restart_from_checkpoint", not problems, good and not off, bool(lost), recovery,
        "; ".join(problems + lost + ([f"{len(off)} converged estimates beyond {SUCCESS_RADIUS_M} m"] if off else [])
                  + (["the lost detector fired after the restart"] if relost else []))
        or f"started from the checkpoint at drive time {first_drive:.1f} s (killed at {drive_kill:.1f} s); "
           f"{part_samples} samples of the cut segment recovered", worst)


def _judge_hang(run: _Run, ns: NotifySocket, b: ApplianceProcess, poller: TruthPoller, nmea: NmeaListener,
                url: str) -> None:
    problems = []
    # Give the hang its time (HANG_AFTER_S after the devices started), then the watchdog's STATUS=.
    stalled = ns.wait_for("STATUS", None, timeout_s=HANG_AFTER_S + 30.0, after=b.started_s,
                          where=lambda m: m.pid == b.pid and "filter loop stalled" in (m.get("STATUS") or ""))
    with poller._cond:
        last_snapshot = max((r[2] for r in poller.rows), default=math.nan)
    pings = [m for m in ns.matching("WATCHDOG", "1", after=b.started_s) if m.pid == b.pid]
    last_ping = max((m.t for m in pings if m.t <= stalled.t), default=math.nan)
    try:
        ns.assert_silent("WATCHDOG", "1", for_s=WATCHDOG_USEC / 1e6, after=stalled.t)
    except AssertionError:
        problems.append("the pings came back after the hang was reported")
    detect_s = last_ping - last_snapshot
    limit_s = LOOP_STALE_S + WATCHDOG_TICK_S + FRAME_SLACK_S
    if not detect_s <= limit_s:
        problems.append(f"the last ping came {detect_s:.2f} s after the loop's last snapshot (limit {limit_s:g} s)")
    if not b.alive():
        problems.append("the process died instead of hanging (systemd's watchdog kills it, not itself)")
    # No position claimed while hung: the NMEA output goes to no fix, /healthz to 503.
    after = [g for g in nmea.after(last_snapshot + NMEA_STALE_S + 0.5)]
    valid_late = [g for g in after if g[1] != 0]
    if not after:
        problems.append("no NMEA sentence after the hang")
    kept = not valid_late and bool(after)
    status, _ = http_get(url + "/healthz")
    if status != 503:
        kept = False
        problems.append(f"/healthz answered {status} while the loop hung")
    recovery = last_ping + WATCHDOG_USEC / 1e6 - last_snapshot  # when systemd would kill and restart it
    run.hang_last_snapshot_s = last_snapshot
    run.results["process_loop_hang"] = ScenarioResult(
        "process_loop_hang", not problems, kept, False, recovery,
        "; ".join(problems + ([f"{len(valid_late)} NMEA fixes with a position after the hang"] if valid_late else []))
        or f"last ping {detect_s:.2f} s after the last snapshot (limit {limit_s:g} s); STATUS={stalled.get('STATUS')}; "
           f"NMEA no fix, /healthz 503")


def _judge_sigterm(run: _Run, ns: NotifySocket, b: ApplianceProcess, rec_dir: Path, ckpt: Path,
                   t_restart: float) -> None:
    problems, lost = [], []
    wall_hang = time.time() - (time.monotonic() - run.hang_last_snapshot_s)
    t_term = time.monotonic()
    b.proc.send_signal(signal.SIGTERM)
    try:
        rc = b.proc.wait(SIGTERM_LIMIT_S)
    except subprocess.TimeoutExpired:
        rc = None
    exit_s = time.monotonic() - t_term
    wall_term = time.time()
    if rc != 0:
        problems.append(f"exit code {rc} (not 0 within {SIGTERM_LIMIT_S:g} s)")
    b.close()
    if not any(m.pid == b.pid for m in ns.matching("STOPPING", "1", after=t_term)):
        problems.append("no STOPPING=1")
    if b.wait_line(r"^summary:", 1.0, after=t_term) is None:
        problems.append("no summary printed")
    if b.wait_line(r"Traceback", 0.0) is not None:
        problems.append("a traceback in the output")
    segs = _segments(rec_dir)
    if any(s.partial for s in segs):
        lost.append(f"a .part left: {[s.path.name for s in segs if s.partial]}")
    try:
        report, _, _, imu = _read_segment(rec_dir, ("gnss", "imu", "odometry", "status", "filter"))
        if not report["complete"]:
            lost.append(f"the recording is not complete: {report['problems']}")
    except Exception as exc:  # noqa: BLE001
        lost.append(f"the recording does not read: {exc}")
        imu = []
    doc, why = _checkpoint(ckpt)
    kept = doc is not None and doc["pose"].converged and (doc["pose"].monotonic_s or 0) > t_restart
    if not kept:
        problems.append(f"no converged checkpoint written by the restarted process ({why or 'an older one'})")
    run.results["process_sigterm"] = ScenarioResult(
        "process_sigterm", not problems, kept, bool(lost), exit_s,
        "; ".join(problems + lost) or f"exit 0 in {exit_s:.2f} s; {len(segs)} segments, all complete; "
                                      f"checkpoint by the restarted process")
    # The recorder kept recording while the loop hung: the IMU (100 Hz) at half its rate or more
    # all through the hang, and the recorder dropped nothing.
    t_from, t_to = wall_hang + 0.5, wall_term - exit_s - 0.5
    hung = [t for t in imu if t_from <= t / 1e9 <= t_to]
    rate_hz = len(hung) / max(1e-9, t_to - t_from)
    drops = re.search(r"(?m)^\s*recording: .*?'drops': (\d+)", b.text())  # the summary's recorder line
    res = run.results.get("process_loop_hang")
    if res is not None and (rate_hz < IMU_RECORDED_HZ or drops is None or int(drops.group(1)) > 0):
        run.results["process_loop_hang"] = ScenarioResult(
            res.scenario, res.survived, res.localization_kept, True, res.recovery_s,
            res.detail + f"; the recording did not go on through the hang (IMU {rate_hz:.0f} Hz recorded, "
                         f"recorder drops {drops.group(1) if drops else 'unknown'})", res.worst_error_m)


def _scenario(name: str):
    def run(ctx: FaultContext) -> ScenarioResult:
        key = str(ctx.tmp)
        if key not in _RUNS:
            _RUNS.clear()  # one suite at a time: a new suite runs its own sequence
            _RUNS[key] = _sequence(ctx)
        res = _RUNS[key].results.get(name)
        return res if res is not None else ScenarioResult(name, False, False, False, math.inf,
                                                          "the sequence did not get this far")
    return run


SCENARIOS: dict[str, StandaloneScenario] = {s.name: s for s in (
    StandaloneScenario("process_kill_9", "kill -9 while recording: closed segments complete, the cut one readable",
                       _scenario("process_kill_9"), category="process"),
    StandaloneScenario("process_restart_from_checkpoint",
                       "after kill -9, a restart resumes from the checkpoint, the vehicle carrying on",
                       _scenario("process_restart_from_checkpoint"), category="process"),
    StandaloneScenario("process_loop_hang", "the filter loop hangs: the watchdog stops pinging and says why",
                       _scenario("process_loop_hang"), category="process"),
    StandaloneScenario("process_sigterm", "SIGTERM: exit 0 within 5 s, the recording closed, a checkpoint",
                       _scenario("process_sigterm"), category="process"),
)}
