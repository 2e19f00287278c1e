"""What the appliance publishes: one immutable snapshot per filter update, and the hub that holds it.

The filter owner loop builds an `ApplianceStatus` after every update and `publish`es it on
the `StatusHub`. Everyone else (NMEA/gpsd output, the HTTP status stream, the recorder, the
systemd STATUS= line, the display) only reads snapshots: `hub.latest()`, or a subscription
that is called with each new snapshot. Nobody outside the owner loop touches the filter.

Coordinates: `x_m`, `y_m` in the map's metric frame (east, north), `heading_rad` counter-
clockwise from grid east; `lat_deg`, `lon_deg` the same position in WGS84, and
`heading_true_deg` clockwise from true north, as NMEA wants it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

STATES = ("starting", "waiting_for_sensors", "localizing", "converged", "degraded", "paused", "stopping")


@dataclass(frozen=True)
class SensorHealth:
    name: str  # "camera", "gnss", "imu", "wheel"
    state: str  # the SensorThread state: opening, running, reconnecting, stopped
    rate_hz: float
    last_sample_age_s: float | None
    errors: int
    drops: int
    fresh: bool  # a sample within the sensor's freshness limit


@dataclass(frozen=True)
class ApplianceStatus:
    """One published snapshot. Plain values only (no arrays except the small particle sample)."""

    seq: int  # increases by one per publish
    monotonic_s: float  # when it was published (time.monotonic)
    utc_s: float | None  # UNIX time of the newest GNSS fix or camera frame behind it, None before any
    state: str  # one of STATES
    converged: bool
    x_m: float | None
    y_m: float | None
    heading_rad: float | None
    sd_x_m: float | None
    sd_y_m: float | None
    sd_heading_rad: float | None
    lat_deg: float | None
    lon_deg: float | None
    heading_true_deg: float | None
    speed_mps: float | None
    row: int | None
    tree_id: int | None
    along_row_m: float | None
    odometry_source: str  # "wheel", "wheel_imu", "gnss", "visual"
    n_particles: int
    sensors: tuple[SensorHealth, ...] = ()
    message: str = ""  # a human-readable line: what the appliance is doing or what is wrong
    frame_number: int | None = None  # the camera frame of the step behind it (None: no frame yet)
    particles_xyh: tuple[tuple[float, float, float], ...] = field(default=(), repr=False)  # downsampled

    @property
    def status_line(self) -> str:
        """The systemd STATUS= text."""
        if self.state == "converged" and self.row is not None:
            return f"converged at row {self.row}, tree {self.tree_id} ({self.odometry_source})"
        if self.state == "localizing":
            return f"localizing ({self.n_particles} particles, {self.odometry_source})"
        return self.message or self.state.replace("_", " ")

    def as_dict(self, with_particles: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if not with_particles:
            d.pop("particles_xyh")
        d["status_line"] = self.status_line
        return d


class StatusHub:
    """The latest snapshot plus subscribers. Thread-safe; subscribers run in the publisher's thread,
    so they must only hand the snapshot on (queue it), never block."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._latest: ApplianceStatus | None = None
        self._subscribers: list[Callable[[ApplianceStatus], None]] = []
        self.subscriber_errors = 0

    def publish(self, status: ApplianceStatus) -> None:
        with self._cond:
            self._latest = status
            subscribers = list(self._subscribers)
            self._cond.notify_all()
        for callback in subscribers:
            try:
                callback(status)
            except Exception:  # one broken consumer must not stop the filter loop or the others
                self.subscriber_errors += 1

    def latest(self) -> ApplianceStatus | None:
        with self._lock:
            return self._latest

    def wait_newer(self, seq: int, timeout_s: float) -> ApplianceStatus | None:
        """The first snapshot with a seq above `seq`, waiting up to `timeout_s`; None on timeout."""
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None and self._latest.seq > seq, timeout=timeout_s)
            latest = self._latest
        return latest if latest is not None and latest.seq > seq else None

    def subscribe(self, callback: Callable[[ApplianceStatus], None]) -> Callable[[], None]:
        """Call `callback(status)` on every publish; returns the function that unsubscribes."""
        with self._lock:
            self._subscribers.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._subscribers:
                    self._subscribers.remove(callback)

        return unsubscribe


def example_status(seq: int = 1, **overrides) -> ApplianceStatus:
    """A converged snapshot with plausible values: for tests and for the outputs' own demos."""
    values: dict[str, Any] = dict(
        seq=seq, monotonic_s=100.0 + seq * 0.1, utc_s=1_765_000_000.0 + seq * 0.1, state="converged",
        converged=True, x_m=105.2, y_m=48.7, heading_rad=1.012, sd_x_m=0.08, sd_y_m=0.07, sd_heading_rad=0.02,
        lat_deg=46.2805123, lon_deg=-119.6801234, heading_true_deg=32.0, speed_mps=0.9, row=7, tree_id=7042,
        along_row_m=42.1, odometry_source="wheel_imu", n_particles=1000,
        sensors=(SensorHealth("camera", "running", 15.0, 0.03, 0, 0, True),
                 SensorHealth("gnss", "running", 10.0, 0.05, 0, 0, True),
                 SensorHealth("imu", "running", 100.0, 0.01, 0, 0, True),
                 SensorHealth("wheel", "running", 50.0, 0.02, 0, 0, True)))
    values.update(overrides)
    return ApplianceStatus(**values)
