"""Fault injection against the running appliance on its simulated devices (issue #8, first part).

    results = run_fault_suite(["camera_unplug", "gnss_garbage"])     # or None: every scenario
    [r.as_dict() for r in results]   # {"scenario", "survived", "localization_kept", "data_lost", "recovery_s", ...}

One appliance (the laptop config on the long serpentine drive, free ports, a temporary
recording directory) runs through every scenario in turn. Before each, it must be converged
and within 0.5 m of the simulated truth. Then the fault is injected through the simulated
device's own controls (the real drivers see a pulled cable, garbage on the line, a reset),
held for the scenario's duration, and lifted. A scenario is

- **survived** when the process, every sensor thread, the perception worker and the filter
  loop are alive afterwards and snapshots kept being published;
- **localization kept** when no converged estimate during or after the fault was more than
  `SUCCESS_RADIUS_M` from the truth, and it was converged and within it again within
  `RECOVERY_LIMIT_S` of the fault's end;
- **data lost** when the recorder dropped or failed to write anything meanwhile;
- **recovery_s**: from the fault's end until a second of snapshots (15 in a row) are
  converged within the radius again.
"""

from __future__ import annotations

import math
import os
import random
import re
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from seetree_appliance.errors import SeeTreeError

SUCCESS_RADIUS_M = 0.5
RECOVERY_LIMIT_S = 30.0
BASELINE_LIMIT_S = 120.0
GOOD_SNAPSHOTS = 15  # a second of estimates in a row, all converged within the radius
REPO_CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "laptop-soak.toml"


@dataclass
class ScenarioResult:
    scenario: str
    survived: bool
    localization_kept: bool
    data_lost: bool
    recovery_s: float
    detail: str = ""
    worst_error_m: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["recovery_s"] = round(self.recovery_s, 2) if math.isfinite(self.recovery_s) else None
        d["worst_error_m"] = round(self.worst_error_m, 3)
        return d


@dataclass(frozen=True)
class Scenario:
    name: str
    what: str
    hold_s: float  # how long the fault lasts (0: a one-off event)
    inject: Callable[[Any], None]  # (rig) -> None
    lift: Callable[[Any], None] = lambda rig: None


def _garbage(n: int, seed: int) -> bytes:
    rng = random.Random(seed)
    return bytes(rng.randrange(256) for _ in range(n))


def _gnss_bad(rig) -> None:
    rig.gnss.inject_garbage(_garbage(2048, 1))
    for _ in range(5):
        rig.gnss.corrupt_next_checksum()


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("camera_unplug", "the camera's cable out for 10 s, then back in", 10.0,
             lambda rig: rig.camera.unplug(), lambda rig: rig.camera.replug()),
    Scenario("gnss_unplug", "the GNSS receiver's cable out for 10 s", 10.0,
             lambda rig: rig.gnss.unplug(), lambda rig: rig.gnss.replug()),
    Scenario("gnss_garbage", "2 KiB of random bytes on the GNSS line and five bad checksums", 0.0, _gnss_bad),
    Scenario("imu_unplug", "the IMU's cable out for 5 s", 5.0,
             lambda rig: rig.imu.unplug(), lambda rig: rig.imu.replug()),
    Scenario("imu_reset", "the BNO085 resets itself mid-run", 0.0, lambda rig: rig.imu.reset()),
    Scenario("wheel_stall", "no wheel odometry for 5 s (250 samples)", 5.0, lambda rig: rig.wheel.unplug(250)),
    Scenario("wheel_garbage", "malformed and random datagrams on the wheel port", 0.0,
             lambda rig: [rig.wheel.inject(b) for b in (b"$SEEWO,1,2*00\r\n", b"not a line\r\n", _garbage(300, 2),
                                                         b"$SEEWO,nan,inf,1*7F\r\n")]),
)}


def _config_text(base: Path, tmp: Path) -> str:
    text = base.read_text()
    root = base.resolve().parents[3]  # the repository: data/configs -> seetree_appliance -> repo
    text = re.sub(r"(?m)^port = \d+", "port = 0", text)
    text = re.sub(r'(?m)^directory = "out/[^"]*"', lambda m: f'directory = "{tmp}/{Path(m.group(0)[13:-1]).name}"',
                  text)
    text = re.sub(r'(?m)^path = "out/[^"]*"', f'path = "{tmp}/checkpoint.json"', text)
    text = text.replace('path = "maps/', f'path = "{root}/maps/').replace('model = "models/', f'model = "{root}/models/')
    return text


class _Watch:
    """Every snapshot's error against the simulated truth, from the hub."""

    def __init__(self, app) -> None:
        self.app = app
        self.lock = threading.Lock()
        self.rows: list[tuple[float, int, bool, float | None]] = []  # (t, seq, converged, error)
        self.unsubscribe = app.hub.subscribe(self._on)

    def _on(self, s) -> None:
        now = time.monotonic()
        err = None
        if s.x_m is not None:
            truth = self.app.truth_xy_at(now)
            if truth is not None:
                err = math.hypot(s.x_m - truth[0], s.y_m - truth[1])
        with self.lock:
            self.rows.append((now, s.seq, bool(s.converged), err))
            if len(self.rows) > 20000:
                del self.rows[:10000]

    def since(self, t0: float) -> list[tuple[float, int, bool, float | None]]:
        with self.lock:
            return [r for r in self.rows if r[0] >= t0]

    def good_after(self, t_s: float, n: int) -> bool:
        """The last `n` snapshots published after `t_s` all converged within the radius."""
        with self.lock:
            rows = [r for r in self.rows[-n:] if r[0] >= t_s]
        return len(rows) >= n and all(conv and e is not None and e <= SUCCESS_RADIUS_M for _, _, conv, e in rows)

    def wait_good(self, limit_s: float, stop: threading.Event, n: int = GOOD_SNAPSHOTS) -> float | None:
        """Seconds until `n` snapshots in a row published from now on are converged within the
        radius (checked on every snapshot), None after `limit_s`."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < limit_s and not stop.is_set():
            if self.good_after(t0, n):
                return time.monotonic() - t0
            latest = self.app.hub.latest()
            self.app.hub.wait_newer(latest.seq if latest else -1, timeout_s=0.5)
        return None


def _alive(app) -> tuple[bool, str]:
    problems = []
    if app.owner.error is not None or not app.owner.alive:
        problems.append(f"filter loop {'failed: ' + str(app.owner.error) if app.owner.error else 'stopped'}")
    if not app.perception.alive:
        problems.append("perception worker stopped")
    for name, t in app.threads.items():
        if not t.alive:
            problems.append(f"sensor thread {name} stopped")
    return not problems, "; ".join(problems)


def _recorder_losses(app) -> tuple[int, int]:
    if app.recorder is None:
        return 0, 0
    st = app.recorder.stats()
    return int(st["drops"]), int(st["errors"])


def run_fault_suite(names: list[str] | None = None, *, config_path: str | Path | None = None,
                    emit: Callable[[str], None] = print) -> list[ScenarioResult]:
    from seetree_appliance.runtime.app import Appliance

    names = list(SCENARIOS) if not names else list(names)
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise SeeTreeError(f"unknown fault scenario(s) {', '.join(unknown)}; choose from {', '.join(SCENARIOS)}")
    base = Path(config_path) if config_path else REPO_CONFIG
    tmp = Path(tempfile.mkdtemp(prefix="seetree-faults-"))
    cfg = tmp / "seetree.toml"
    cfg.write_text(_config_text(base, tmp))
    app = Appliance.from_config_file(str(cfg))
    if app.rig is None:
        raise SeeTreeError(f"{base}: the fault suite needs simulated devices (source = \"sim\")")
    stop = threading.Event()
    results: list[ScenarioResult] = []
    watch = _Watch(app)
    app.start()
    try:
        for name in names:
            sc = SCENARIOS[name]
            settle = watch.wait_good(BASELINE_LIMIT_S, stop)
            if settle is None:
                results.append(ScenarioResult(name, _alive(app)[0], False, False, math.inf,
                                              "not localized before the fault (baseline)"))
                emit(f"{name}: no baseline (not converged within {SUCCESS_RADIUS_M} m)")
                continue
            drops0, errors0 = _recorder_losses(app)
            seq0 = app.hub.latest().seq
            t_fault = time.monotonic()
            emit(f"{name}: {sc.what}")
            sc.inject(app.rig)
            if sc.hold_s > 0:
                stop.wait(sc.hold_s)  # the fault's duration (what is being tested), not synchronisation
            sc.lift(app.rig)
            t_end = time.monotonic()
            recovery = watch.wait_good(RECOVERY_LIMIT_S, stop)
            rows = watch.since(t_fault)
            errors = [e for _, _, conv, e in rows if conv and e is not None]
            worst = max(errors) if errors else 0.0
            ok, why = _alive(app)
            published = app.hub.latest().seq > seq0
            drops1, errors1 = _recorder_losses(app)
            left = any(conv and e is not None and e > SUCCESS_RADIUS_M for _, _, conv, e in rows)
            kept = recovery is not None and not left
            rec_s = recovery if recovery is not None else math.inf
            detail = why or ("" if published else "no snapshot published after the fault")
            res = ScenarioResult(name, ok and published, kept, drops1 > drops0 or errors1 > errors0, rec_s, detail,
                                 worst)
            results.append(res)
            emit(f"  survived {res.survived}, localization kept {res.localization_kept}, data lost {res.data_lost}, "
                 f"recovery {res.as_dict()['recovery_s']} s, worst converged error {worst:.2f} m"
                 f"{'  (' + detail + ')' if detail else ''}  [fault {t_end - t_fault:.1f} s]")
    finally:
        stop.set()
        watch.unsubscribe()
        app.stop()
        if os.environ.get("SEETREE_KEEP_FAULT_DIR") is None:  # set it to look at the recording and logs
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            emit(f"kept {tmp}")
    return results
