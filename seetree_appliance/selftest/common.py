"""What every fault scenario shares (issue #8): the result, the two kinds of scenario, the
watch on the estimate's error, and the config the suite runs the appliance with.

Two kinds of scenario:

- `LiveScenario`: a fault injected into the one appliance the suite keeps running (the laptop
  config on the long serpentine drive). `inject(ctx)` starts it, it is held `hold_s`, `lift(ctx)`
  ends it, and `verdict(ctx)` (optional) returns what the scenario itself found wrong (a 500 from
  the status port, a file left half-written), or None. Survival, localization and data loss are
  measured the same way for all of them (`seetree_appliance.selftest.faults`). `odometry`
  (optional) runs it with that odometry source configured, as the display would switch it (the
  suite waits until the source is in use before the fault, and switches back after);
  `before_start` (optional) is applied to the appliance before it starts (a device that does not
  answer at power-on), and such scenarios run first.
- `StandaloneScenario`: one that needs its own process or none, such as kill -9, a restart from
  the checkpoint or a malformed map. `run(ctx)` returns the `ScenarioResult` itself.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

# The scenarios build their configs with this: free ports, outputs under the temporary directory.
from seetree_appliance.sim.runnable_config import CONFIGS, REPO_ROOT  # noqa: F401
from seetree_appliance.sim.runnable_config import runnable_config_text as sim_config_text  # noqa: F401

SUCCESS_RADIUS_M = 0.5
RECOVERY_LIMIT_S = 30.0
BASELINE_LIMIT_S = 120.0
GOOD_SNAPSHOTS = 15  # a second of estimates in a row, all converged within the radius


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

    @property
    def passed(self) -> bool:
        return self.survived and self.localization_kept and not self.data_lost


@dataclass
class FaultContext:
    """Handed to every scenario: the temporary directory, and for live ones the running
    appliance, its simulated rig and the watch. `state` carries what inject leaves for lift and
    verdict."""

    tmp: Path
    emit: Callable[[str], None] = print
    app: Any = None
    watch: "Watch | None" = None
    logs: Any = None  # the runtime.logs.LoggingHandle of the live appliance (its log file)
    stop: threading.Event = field(default_factory=threading.Event)
    state: dict[str, Any] = field(default_factory=dict)

    @property
    def rig(self):
        return self.app.rig if self.app is not None else None


def _nothing(ctx: FaultContext) -> None:
    return None


@dataclass(frozen=True)
class LiveScenario:
    name: str
    what: str
    hold_s: float  # how long the fault lasts (0: a one-off event)
    inject: Callable[[FaultContext], None]
    lift: Callable[[FaultContext], None] = _nothing
    verdict: Callable[[FaultContext], str | None] = _nothing
    category: str = ""
    odometry: str = ""  # run with this odometry source configured ("": the config's)
    before_start: Callable[[FaultContext], None] | None = None


@dataclass(frozen=True)
class StandaloneScenario:
    name: str
    what: str
    run: Callable[[FaultContext], ScenarioResult]
    category: str = ""


Scenario = LiveScenario | StandaloneScenario


class Watch:
    """Every snapshot's error against the simulated truth, from the hub."""

    def __init__(self, app) -> None:
        self.app = app
        self.lock = threading.Lock()
        self.rows: list[tuple[float, int, bool, float | None]] = []  # (t, seq, converged, error)
        self.info: dict[int, dict] = {}  # seq -> the error's make-up (see describe)
        self.unsubscribe = app.hub.subscribe(self._on)

    def _on(self, s) -> None:
        now = time.monotonic()
        err = None
        info = None
        if s.x_m is not None:
            truth = self.app.sim_truth_at(now)
            if truth is not None:
                dx, dy = s.x_m - truth["x_m"], s.y_m - truth["y_m"]
                err = math.hypot(dx, dy)
                c, si = math.cos(truth["heading_rad"]), math.sin(truth["heading_rad"])
                # what a miss is made of, for its report (`describe`)
                info = dict(along_m=dx * c + dy * si, across_m=-dx * si + dy * c,
                            sd_m=max(s.sd_x_m or 0.0, s.sd_y_m or 0.0), source=s.odometry_source,
                            drive_time_s=truth["drive_time_s"], n=s.n_particles)
        with self.lock:
            self.rows.append((now, s.seq, bool(s.converged), err))
            if info is not None:
                self.info[s.seq] = info
            if len(self.rows) > 20000:
                del self.rows[:10000]
                first = self.rows[0][1]
                self.info = {k: v for k, v in self.info.items() if k >= first}

    def describe(self, rows: list[tuple[float, int, bool, float | None]], t0: float) -> str:
        """The worst converged snapshot among `rows`: when (from `t0`), along and across the
        truth's heading, the estimate's own spread, the odometry in use and the drive time."""
        worst = max((r for r in rows if r[2] and r[3] is not None), key=lambda r: r[3], default=None)
        if worst is None:
            return ""
        with self.lock:
            info = self.info.get(worst[1])
        if info is None:
            return f"worst converged error {worst[3]:.3f} m at +{worst[0] - t0:.1f} s"
        return (f"worst converged error {worst[3]:.3f} m at +{worst[0] - t0:.1f} s (along {info['along_m']:+.2f} m, "
                f"across {info['across_m']:+.2f} m, estimate sd {info['sd_m']:.2f} m, {info['source']} odometry, "
                f"{info['n']} particles, drive time {info['drive_time_s']:.1f} s)")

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


def wait_for(condition: Callable[[], bool], limit_s: float, stop: threading.Event, poll_s: float = 0.1) -> bool:
    """True once `condition()` holds (checked every `poll_s` on the stop event), False after `limit_s`."""
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 >= limit_s or stop.wait(poll_s):
            return bool(condition())
    return True


def alive(app) -> tuple[bool, str]:
    problems = []
    if app.owner.error is not None or not app.owner.alive:
        problems.append(f"filter loop {'failed: ' + str(app.owner.error) if app.owner.error else 'stopped'}")
    if not app.perception.alive:
        problems.append("perception worker stopped")
    for name, t in app.threads.items():
        if not t.alive:
            problems.append(f"sensor thread {name} stopped")
    return not problems, "; ".join(problems)


def recorder_losses(app) -> tuple[int, int]:
    if app.recorder is None:
        return 0, 0
    st = app.recorder.stats()
    return int(st["drops"]), int(st["errors"])
