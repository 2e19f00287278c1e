"""The filter owner loop: the one thread that touches the particle filter.

Each iteration it
1. moves every new GNSS, IMU and wheel sample from the sensor queues into a pending heap;
2. takes the perception worker's trunk observations in frame order, and per frame: applies
   the pending samples received up to the frame (to `LiveOdometry`, GNSS converted to the map
   frame, and to `GnssHealth`), in receipt order; `predict` with the chosen odometry source's
   increment since the previous frame, then `update` with the trunks (and the IMU heading for
   the sources that use it). A step never sees a sample newer than its frame, so it does not
   depend on when the loop got to it: `seetree replay` repeats it exactly;
3. publishes one `ApplianceStatus` on the hub;
4. stamps `heartbeat_s`, which the watchdog reads: a loop that stops iterating stops the pings.

Before the first update it waits for the first GNSS fix (up to `first_fix_wait_s` after the
first frame, when GNSS is on), then starts the filter from the start policy
(runtime/startup.py `choose_start`: a recent checkpoint, else the first fix's 100 m2, else the
configured area or the whole map). After each update the lost detector may re-initialise the
filter globally (a kidnapped vehicle), and a trusted converged pose is checkpointed. With
GNSS odometry, `GnssHealth` watches every fix and `OdometrySelector` falls back to the next
source while GNSS is unhealthy. Commands from other threads (reset, a new start area,
another odometry source) go through `commands` and are applied here, between frames.

`record` (the recorder) receives every `TrunkObservations` the loop consumes and a
`FilterEvent` for every (re)initialisation and reset, with the seed of the new filter's
generator (drawn from `filter_seed`): with the sensor samples, what replay needs.
"""

from __future__ import annotations

import heapq
import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import DEFAULT_MOTION_NOISE, StartArea
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.runtime.events import FilterEvent
from seetree_appliance.runtime.live_odometry import USES_IMU, Increment, LiveOdometry
from seetree_appliance.runtime.status import ApplianceStatus, SensorHealth, StatusHub
from seetree_appliance.sensors.thread import SampleQueue

logger = logging.getLogger("seetree.runtime")

FRESH_LIMIT_S = {"camera": 1.0, "gnss": 1.5, "imu": 0.5, "wheel": 0.5}
# A source without data for a frame is bridged by the first of these that has it.
BRIDGE_ORDER = ("wheel_imu", "gnss", "wheel")
BRIDGE_NEEDS = {"wheel_imu": ("wheel", "imu"), "gnss": ("gnss", "imu"), "wheel": ("wheel",)}
# Samples are applied in receipt order, each kind's in its queue order; ties in this kind order.
SAMPLE_ORDER = {"imu": 0, "wheel": 1, "gnss": 2}
# With no frame for a while, samples older than this are applied anyway (bounded memory); a
# frame that arrives later than this after its samples is a stalled pipeline.
PENDING_LIMIT_S = 2.0
PARTICLE_SAMPLE = 500  # particles in each published snapshot (for the display)


@dataclass
class Supervision:
    """The start policy, lost detector, checkpoints and GNSS health the owner applies."""

    startup: Any  # runtime.startup.StartupSettings
    lost: Any = None  # runtime.startup.LostDetector
    checkpointer: Any = None  # runtime.checkpoint.Checkpointer
    gnss_health: Any = None  # runtime.gnss_health.GnssHealth
    selector: Any = None  # runtime.gnss_health.OdometrySelector (odometry = gnss only)
    gnss_enabled: bool = True
    first_fix_wait_s: float = 5.0


@dataclass(frozen=True)
class Command:
    kind: str  # "reset", "start_area", "odometry", "pause", "resume", "params" (see _apply_commands)
    value: Any = None


class FilterOwner:
    def __init__(self, orchard_map: OrchardMap, filter_factory: Callable[[str, int], ParticleFilter],
                 odometry_source: str, hub: StatusHub, observations: SampleQueue,
                 sensor_queues: dict[str, SampleQueue], sensor_stats: Callable[[], dict[str, dict]],
                 supervision: Supervision, *, required_sensors: tuple[str, ...] = ("camera",), clock: Callable[[], float] = time.monotonic,
                 on_update: Callable[[ApplianceStatus, "FilterOwner"], None] | None = None,
                 filter_seed: int | None = None, record: Callable[[Any], None] | None = None) -> None:
        self.map = orchard_map
        self.filter_factory = filter_factory
        self.odometry_source = odometry_source
        self.hub = hub
        self.observations = observations
        self.sensor_queues = sensor_queues
        self.sensor_stats = sensor_stats
        self.supervision = supervision
        self.configured_source = odometry_source
        self.source_reason = "configured"
        self._first_frame_s: float | None = None
        self._last_wheel_s: float | None = None
        self.restarts = 0
        self.required_sensors = required_sensors
        self.on_update = on_update
        self.record = record  # the observations it consumes and the FilterEvents (the recorder)
        # Every filter it makes draws its seed from here (recorded in the FilterEvent, for replay).
        self._seed_rng = np.random.default_rng(filter_seed)
        self._pending: list[tuple[float, int, int, str, Any]] = []  # heap of samples not yet applied
        self._pending_n = 0
        self._last_frame_number = -1
        self.paused = False  # the display's "stop": frames are not stepped until "resume"
        self._last_speed_mps = 0.0
        self._bridging: str | None = None
        # sources the loop may bridge a stalled one with (their sensors are on)
        have = set(sensor_queues) | {"camera"}
        self.bridge_sources = tuple(s for s, needs in BRIDGE_NEEDS.items() if all(n in have for n in needs))
        self.param_overrides: dict[str, float] = {}  # localization.params.TUNABLE_PARAMS set from the display
        self._clock = clock
        self.odometry = LiveOdometry()
        self.commands: queue.Queue[Command] = queue.Queue()
        self.pf: ParticleFilter | None = None
        self.first_fix = None  # the first GNSS fix with a position
        self.last_imu = None
        self.last_gnss = None
        self._last_frame_s: float | None = None
        self._seq = 0
        self.heartbeat_s = clock()
        self.hang = threading.Event()  # tests: make the loop hang (the watchdog must notice)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="filter-owner", daemon=True)
        self.frames = 0
        self.latency_ms: list[float] = []
        self.state = "waiting_for_sensors"
        self.started_from = ""
        self.error: BaseException | None = None

    # -- control ---------------------------------------------------------------------------
    def start(self) -> "FilterOwner":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> bool:
        self._stop.set()
        self.hang.clear()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # -- the loop --------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                while self.hang.is_set() and not self._stop.is_set():  # a hung loop: no heartbeat
                    self._stop.wait(0.05)
                self.heartbeat_s = self._clock()
                self._apply_commands()
                self._drain_sensors()
                obs = self.observations.get(timeout_s=0.05)
                if obs is None:
                    self._apply_samples_until(self._clock() - PENDING_LIMIT_S)
                    if self.pf is None:
                        self._publish(None)  # still waiting: the status says so
                    continue
                for o in [obs] + self.observations.drain():
                    self._drain_sensors()
                    self._on_frame(o)
        except Exception as exc:  # recorded for the assembly: a dead owner loop must stop the watchdog
            logger.exception("filter owner loop failed")
            self.error = exc

    def _apply_commands(self) -> None:
        while True:
            try:
                cmd = self.commands.get_nowait()
            except queue.Empty:
                return
            if cmd.kind == "reset":
                self.pf = None
                self._last_frame_s = None
                self._emit(FilterEvent(self._clock(), self._last_frame_number, "reset", "command", "command"))
                logger.info("filter reset by command")
            elif cmd.kind == "start_area":
                self._initialize(cmd.value, "a start area from the display", phase="command")
            elif cmd.kind == "odometry":
                # The configured source: the next frames' increments, and the next filter's parameters.
                self.set_configured_source(cmd.value)
                self._emit(FilterEvent(self._clock(), self._last_frame_number, "odometry", "command", "command",
                                       source=str(cmd.value)))
            elif cmd.kind in ("pause", "resume"):
                self.set_paused(cmd.kind == "pause")
                self._emit(FilterEvent(self._clock(), self._last_frame_number, cmd.kind, "command", "command"))
            elif cmd.kind == "params":
                self.set_params(dict(cmd.value))
                self._emit(FilterEvent(self._clock(), self._last_frame_number, "params", "command",
                                       json.dumps(self.param_overrides, sort_keys=True)))

    def _drain(self, name: str) -> list:
        q = self.sensor_queues.get(name)
        return q.drain() if q is not None else []

    def _drain_sensors(self) -> None:
        """Move the sensors' new samples into the pending heap (applied by `_apply_samples_until`)."""
        for name in SAMPLE_ORDER:
            for s in self._drain(name):
                self.add_sample(name, s)

    def add_sample(self, name: str, sample: Any) -> None:
        self._pending_n += 1
        heapq.heappush(self._pending, (float(sample.receipt_s), SAMPLE_ORDER[name], self._pending_n, name, sample))

    def _apply_samples_until(self, t_s: float) -> None:
        """Apply the pending samples received at or before `t_s`, in receipt order.

        A frame's step sees exactly the samples received up to the frame (causal): the same
        samples whenever the loop gets to it, so `seetree replay` reproduces it."""
        health = self.supervision.gnss_health
        pending = self._pending
        while pending and pending[0][0] <= t_s:
            _, _, _, name, s = heapq.heappop(pending)
            if name == "imu":
                self.odometry.add_imu(s.receipt_s, s.heading_map_rad)
                self.last_imu = s
            elif name == "wheel":
                self.odometry.add_wheel(s.receipt_s, s.speed_mps, s.yaw_rate_rps)
                if health is not None and self._last_wheel_s is not None:
                    health.on_motion(s.receipt_s, s.speed_mps * (s.receipt_s - self._last_wheel_s),
                                     self.odometry.imu_heading_at(s.receipt_s))
                self._last_wheel_s = s.receipt_s
            else:
                if health is not None:
                    health.on_fix(s)
                if s.lat_deg is None or s.lon_deg is None or s.fix_quality == 0:
                    continue
                x, y = self.map.frame.to_xy(s.lon_deg, s.lat_deg)
                self.odometry.add_gnss(s.receipt_s, float(x), float(y))
                self.last_gnss = s
                if self.first_fix is None:
                    self.first_fix = s

    def _emit(self, item: Any) -> None:
        if self.record is not None:
            self.record(item)

    def _initialize(self, area: StartArea, reason: str, n_particles: int | None = None,
                    is_global: bool = True, source: str | None = None, *, phase: str = "before_frame",
                    seed: int | None = None, frame: Any = None, origin_xy: tuple[float, float] | None = None) -> None:
        if seed is None:
            seed = int(self._seed_rng.integers(2**63))
        t, number = (frame.receipt_s, frame.frame_number) if frame is not None else (self._clock(), self._last_frame_number)
        self._emit(FilterEvent.initialize(t, number, phase, area, seed=seed, n_particles=n_particles, reason=reason,
                                          source=source, is_global=is_global))
        self.pf = self.filter_factory(self.configured_source, seed)
        if self.param_overrides:
            from seetree_appliance.localization.params import with_overrides

            self.pf.params = with_overrides(self.pf.params, self.param_overrides)
        self.pf.initialize(area, n_particles)
        self.started_from = reason
        if self.supervision.lost is not None:
            self.supervision.lost.reset(global_start=is_global, start_source=source, recovery_origin_xy=origin_xy)
        logger.info("filter initialised from %s: %d particles in %.0f m2 at (%.1f, %.1f)", reason,
                    self.pf.n_particles, area.area_m2, area.centre_x_m, area.centre_y_m)

    def _start(self, obs: Any) -> bool:
        """Start the filter by the policy; False while it still waits for a first GNSS fix."""
        from seetree_appliance.runtime.startup import choose_start

        t = obs.receipt_s
        sup = self.supervision
        if self._first_frame_s is None:
            self._first_frame_s = t
        if self.first_fix is None and sup.gnss_enabled and t - self._first_frame_s < sup.first_fix_wait_s:
            return False
        checkpoint = sup.checkpointer.read() if sup.checkpointer is not None else None
        heading = self.odometry.imu_heading_at(t)
        d = choose_start(checkpoint, self.first_fix, None, self.map, sup.startup, heading)
        self._initialize(d.area, d.reason, d.n_particles, d.is_global, d.source, frame=obs)
        self.started_from = d.source
        return True

    def _recover(self, verdict: Any, obs: Any) -> None:
        """A lost verdict: re-initialise about the estimate first, globally when that failed."""
        from seetree_appliance.runtime.startup import recovery_start

        lost = self.supervision.lost
        est = self.pf.estimate() if self.pf is not None else None
        d = recovery_start(self.map, self.supervision.startup, verdict,
                           (est.x_m, est.y_m) if est is not None else None, self.started_from,
                           lost.travel_since_start_m, self.odometry.imu_heading_at(obs.receipt_s))
        logger.warning("lost (%s): re-initialising over %s", verdict.reason or verdict.trigger, d.reason)
        self.restarts += 1
        self._initialize(d.area, d.reason, d.n_particles, d.source == "global", d.source, phase="after_frame",
                         frame=obs, origin_xy=(est.x_m, est.y_m) if est is not None else None)
        self.started_from = d.source

    def _source_now(self, t: float) -> str:
        sel = self.supervision.selector
        if sel is None:
            return self.configured_source
        decision = sel.select(t)
        if decision.source != self.odometry_source:
            logger.warning("odometry source %s -> %s (%s)", self.odometry_source, decision.source, decision.reason)
        self.source_reason = decision.reason
        return decision.source

    def _on_frame(self, obs) -> ApplianceStatus:
        """One frame's filter step (or a wait for the start); the observations are recorded after it."""
        try:
            return self._step(obs)
        finally:
            self._last_frame_number = obs.frame_number
            self._emit(obs)

    def _step(self, obs) -> ApplianceStatus:
        t = obs.receipt_s
        self._apply_samples_until(t)
        self.odometry.add_vo(t, obs.vo_forward_m)
        if self.paused:
            return self._publish(obs)
        if self.pf is None:
            if not self._start(obs):  # waiting for the first GNSS fix
                return self._publish(obs)
            self._last_frame_s = t
        pf = self.pf
        self.odometry_source = self._source_now(t)
        distance = 0.0
        if self._last_frame_s is not None and t > self._last_frame_s:
            dt = t - self._last_frame_s
            source, inc = self._increment(self._last_frame_s, t)
            if inc is not None:
                distance = inc.distance_m
                pf.predict(inc.distance_m, inc.dheading_rad, dt, noise=DEFAULT_MOTION_NOISE[source],
                           noise_scale=inc.noise_scale)
                if source == self.odometry_source and dt > 0:
                    self._last_speed_mps = inc.distance_m / dt
            else:
                # No source has this interval (a stalled wheel bridge, say): carry on at the last
                # speed with the IMU's heading change, and widen the cloud for the unknown.
                dh = self.odometry._imu_dheading(self._last_frame_s, t) if USES_IMU[self.odometry_source] else None
                distance = self._last_speed_mps * dt
                pf.predict(distance, dh or 0.0, dt, noise=DEFAULT_MOTION_NOISE[self.odometry_source],
                           noise_scale=3.0)
        self._last_frame_s = t
        heading = self.odometry.imu_heading_at(t) if USES_IMU[self.odometry_source] else None
        pf.update(obs.xy_m, obs.width_m, obs.is_post, heading)
        self._after_update(pf, obs, distance)
        sup = self.supervision
        if sup.checkpointer is not None:
            trusted = sup.lost.trusted if sup.lost is not None else True
            sup.checkpointer.offer(self.pf.estimate(), self.odometry_source, trusted=trusted)
        self.frames += 1
        status = self._publish(obs)
        self.latency_ms.append((self._clock() - t) * 1e3)
        if len(self.latency_ms) > 5000:
            del self.latency_ms[:2500]
        if self.on_update is not None:
            self.on_update(status, self)
        return status

    def _increment(self, t0: float, t1: float):
        """(source, increment) for [t0, t1]: the chosen source's, else the first other source that
        has the interval (a stalled source is bridged, not dropped), else (source, None)."""
        inc = self.odometry.increment(self.odometry_source, t0, t1)
        if inc is not None:
            return self.odometry_source, inc
        for other in BRIDGE_ORDER:
            if other != self.odometry_source and other in self.bridge_sources:
                inc = self.odometry.increment(other, t0, t1)
                if inc is not None:
                    if self._bridging != other:
                        logger.warning("odometry %s has no data for this frame: bridging with %s",
                                       self.odometry_source, other)
                    self._bridging = other
                    return other, Increment(inc.distance_m, inc.dheading_rad, max(inc.noise_scale, 2.0))
        if self._bridging is not None:
            self._bridging = None
        return self.odometry_source, None

    def _after_update(self, pf: ParticleFilter, obs: Any, distance_m: float) -> None:
        """The lost detector: a kidnapped vehicle re-initialises globally (replay: the recorded events)."""
        lost = self.supervision.lost
        if lost is not None:
            verdict = lost.update(pf, obs.xy_m, obs.width_m, obs.is_post, distance_m)
            if verdict.lost:
                self._recover(verdict, obs)

    def set_paused(self, paused: bool) -> None:
        self.paused = bool(paused)
        if self.paused:
            self._last_frame_s = None  # no increment across the pause: the next frame widens the cloud
        logger.info("filter %s by command", "paused" if self.paused else "resumed")

    def set_params(self, overrides: dict[str, float]) -> None:
        """Apply TUNABLE_PARAMS to the running filter and every later one (ValueError when out of bounds)."""
        from seetree_appliance.localization.params import FilterParams, with_overrides

        merged = {**self.param_overrides, **overrides}
        checked = with_overrides(self.pf.params if self.pf is not None else FilterParams(), merged)
        if self.pf is not None:
            self.pf.params = checked
        self.param_overrides = merged
        logger.info("filter parameters now %s", merged)

    def set_configured_source(self, source: str) -> None:
        self.configured_source = self.odometry_source = str(source)
        logger.info("odometry source now %s", self.configured_source)

    # -- publishing ------------------------------------------------------------------------
    def _health(self) -> tuple[SensorHealth, ...]:
        out = []
        for name, s in self.sensor_stats().items():
            age = s.get("last_sample_age_s")
            out.append(SensorHealth(name, s.get("state", "?"), float(s.get("rate_hz", 0.0)), age,
                                    int(s.get("errors", 0)), int(s.get("drops", 0)),
                                    age is not None and age <= FRESH_LIMIT_S.get(name, 1.0)))
        return tuple(out)

    def _publish(self, obs) -> ApplianceStatus:
        self._seq += 1
        health = self._health()
        pf = self.pf
        fields: dict[str, Any] = dict(x_m=None, y_m=None, heading_rad=None, sd_x_m=None, sd_y_m=None,
                                      sd_heading_rad=None, lat_deg=None, lon_deg=None, heading_true_deg=None,
                                      row=None, tree_id=None, along_row_m=None, converged=False, n_particles=0)
        if pf is None:
            missing = [h.name for h in health if h.name in self.required_sensors and not h.fresh]
            state = "waiting_for_sensors"
            message = ("waiting for " + ", ".join(missing)) if missing else "waiting for the start position"
            if self.paused:
                state, message = "paused", "filter stopped from the display"
            particles = ()
        else:
            est = pf.estimate()
            lon, lat = self.map.frame.to_lonlat(est.x_m, est.y_m)
            conv = self.map.frame.grid_convergence_rad(float(lon), float(lat))
            # NMEA heading: clockwise from true north. Map heading: CCW from grid east.
            true_deg = (90.0 - math.degrees(est.heading_rad - conv)) % 360.0
            fields.update(x_m=est.x_m, y_m=est.y_m, heading_rad=est.heading_rad, sd_x_m=est.sd_x_m,
                          sd_y_m=est.sd_y_m, sd_heading_rad=est.sd_heading_rad, lat_deg=float(lat),
                          lon_deg=float(lon), heading_true_deg=true_deg, row=est.row, tree_id=est.tree_id,
                          along_row_m=est.along_row_m, converged=est.converged, n_particles=est.n_particles)
            stale = [h.name for h in health if h.name in self.required_sensors and not h.fresh]
            state = "degraded" if stale else ("converged" if est.converged else "localizing")
            message = ("stale: " + ", ".join(stale)) if stale else ""
            if self.paused:
                state, message = "paused", "filter stopped from the display (the last estimate, not updated)"
            particles = tuple(map(tuple, pf.particle_sample(PARTICLE_SAMPLE).round(3).tolist()))
        self.state = state
        speed = None
        if self.last_gnss is not None and self.last_gnss.speed_mps is not None:
            speed = float(self.last_gnss.speed_mps)
        utc = None
        if self.last_gnss is not None and self.last_gnss.device_time_s is not None:
            utc = _utc_from_fix(self.last_gnss)
        status = ApplianceStatus(seq=self._seq, monotonic_s=self._clock(), utc_s=utc, state=state,
                                 speed_mps=speed, odometry_source=self.odometry_source, sensors=health,
                                 message=message, particles_xyh=particles,
                                 frame_number=obs.frame_number if obs is not None else None, **fields)
        self.hub.publish(status)
        return status

    def latency_summary(self) -> dict:
        lat = np.array(self.latency_ms[-2000:]) if self.latency_ms else np.array([np.nan])
        return {"frames": self.frames, "latency_ms_median": round(float(np.nanmedian(lat)), 1),
                "latency_ms_p95": round(float(np.nanpercentile(lat, 95)), 1)}


def _utc_from_fix(fix) -> float | None:
    """UNIX seconds of a fix: its RMC date plus its UTC seconds of the day, else today's date."""
    import datetime as dt

    try:
        day = dt.date.fromisoformat(fix.date_utc) if fix.date_utc else dt.datetime.now(dt.timezone.utc).date()
    except ValueError:
        return None
    midnight = dt.datetime(day.year, day.month, day.day, tzinfo=dt.timezone.utc).timestamp()
    return midnight + float(fix.device_time_s)
