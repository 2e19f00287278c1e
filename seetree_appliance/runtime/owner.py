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

Odometry faults. The chosen source's increment is used only when its sensors have data for the
frame's interval; otherwise the first source of BRIDGE_ORDER that has is used (a stalled
source is bridged, not dropped). The IMU counts as having data only when it is fresh (a report
within IMU_FRESH_S of the frame), has been so since the interval began, and is not stuck
(`ImuWatch`: the same quaternion, bit for bit, for IMU_FROZEN_S while the wheels moved
IMU_FROZEN_MIN_TRAVEL_M: a real sensor on a moving vehicle never repeats itself); without it the
heading change comes from the wheels and no IMU heading weighs the particles. With GNSS as the
configured source, `OdometrySelector` (GnssHealth) decides whether GNSS may be used, however it
became the configured source (the config, or the display).

No usable camera frame for DR_AFTER_S (unplugged, stalled, damaged or blind frames, which give
no observations) does not silence the loop: every DR_PERIOD_S it publishes the last estimate
carried forward on odometry (dead reckoning, state "degraded", the spread widened), from a
copy of the samples that the filter never sees, so `seetree replay` still repeats the filter's
steps exactly. The next frame steps the filter over the whole gap.

`record` (the recorder) receives every `TrunkObservations` the loop consumes and a
`FilterEvent` for every (re)initialisation and reset, with the seed of the new filter's
generator (drawn from `filter_seed`): with the sensor samples, what replay needs.
"""

from __future__ import annotations

import collections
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
from seetree_appliance.odometry.increments import velocity_from_speed_course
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
# A queued frame this much older than the loop's clock is skipped when a newer one waits (_consume):
# two frames at 15 fps, so that jitter skips nothing and a backlog lasts at most this long.
OBS_STALE_S = 0.15
PARTICLE_SAMPLE = 500  # particles in each published snapshot (for the display)
IMU_FRESH_S = 0.3  # the newest IMU report at a frame's end older than this: no IMU for the frame
IMU_FROZEN_S = 0.5  # the same quaternion this long ...
IMU_FROZEN_MIN_TRAVEL_M = 0.2  # ... while the wheels moved this far: the IMU's fusion is stuck
DR_AFTER_S = 0.5  # no frame stepped for this long: publish dead-reckoned estimates ...
DR_PERIOD_S = 0.1  # ... this often
DR_SD_FRAC = 0.05  # dead reckoning widens the spread by this fraction of the distance ...
DR_SD_M_PER_SQRT_S = 0.02  # ... and this per square root of a second


class ImuWatch:
    """Whether the IMU's heading may be used for an interval: fresh since the interval began, and
    not stuck. Fed in receipt order (IMU reports and wheel travel): the same verdicts in replay."""

    def __init__(self) -> None:
        self.last_s: float | None = None  # receipt of the newest report
        self.usable_since_s: float | None = None  # receipt from which its heading is good (again)
        self.frozen = False
        self.frozen_count = 0
        self.travel_m = 0.0  # wheel travel so far (|distance|)
        self._quat = None
        self._same_since_s = 0.0
        self._travel_at_same = 0.0

    def on_wheel(self, distance_m: float) -> None:
        self.travel_m += abs(distance_m)

    def on_imu(self, t_s: float, quaternion) -> str | None:
        """Take one report (`quaternion`: what it reports, compared for equality); a message when
        it turns stuck or comes back."""
        message = None
        if self.last_s is None or t_s - self.last_s > IMU_FRESH_S:  # first report, or back after a gap
            self.usable_since_s = t_s
        if quaternion != self._quat:
            if self.frozen:
                self.frozen = False
                self.usable_since_s = t_s
                message = (f"the IMU's rotation changes again after {t_s - self._same_since_s:.1f} s: "
                           "using its heading again")
            self._quat, self._same_since_s, self._travel_at_same = quaternion, t_s, self.travel_m
        elif (not self.frozen and t_s - self._same_since_s >= IMU_FROZEN_S
              and self.travel_m - self._travel_at_same >= IMU_FROZEN_MIN_TRAVEL_M):
            self.frozen = True
            self.frozen_count += 1
            message = (f"the IMU reports the same rotation for {t_s - self._same_since_s:.1f} s while the wheels "
                       f"moved {self.travel_m - self._travel_at_same:.2f} m: its fusion is stuck; heading "
                       "changes from the wheels until it moves again")
        self.last_s = t_s
        return message

    def usable(self, t0_s: float, t1_s: float) -> bool:
        return (not self.frozen and self.last_s is not None and self.last_s >= t1_s - IMU_FRESH_S
                and self.usable_since_s is not None and self.usable_since_s <= t0_s)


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
        self._gnss_convergence_rad: float | None = None  # the map grid's at the first fix with a velocity
        self._bridging: str | None = None
        self.imu = ImuWatch()
        # the source each step's increment came from, when it changed: (frame time, source, why)
        self.increment_sources: collections.deque = collections.deque(maxlen=64)
        self._step_source: str | None = None
        # dead reckoning while no frame comes (module docstring): its own copy of the samples
        self._dr_odometry = LiveOdometry()
        self._dr: dict[str, Any] | None = None  # the pose carried forward, from the last step's estimate
        self._dr_published_s = -math.inf
        self.dead_reckoned = 0  # snapshots published from dead reckoning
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
        self.observations_skipped = 0  # stale frames skipped to catch up (_consume)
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
                    else:
                        self._dead_reckon(self._clock())
                    continue
                self._consume([obs] + self.observations.drain())
        except Exception as exc:  # recorded for the assembly: a dead owner loop must stop the watchdog
            logger.exception("filter owner loop failed")
            self.error = exc

    def _consume(self, batch: list) -> None:
        """Steps the filter on the queued observations, oldest first. One older than OBS_STALE_S
        while a newer one waits is skipped (counted in `observations_skipped`): a loop that fell
        behind (slow steps on a loaded CPU) catches up on the newest frame instead of publishing
        estimates a second old. The newest is always stepped, and a trunk stays in view for
        seconds, so a skipped frame's trunks are in the next."""
        for i, obs in enumerate(batch):
            if i < len(batch) - 1 and self._clock() - obs.receipt_s > OBS_STALE_S:
                self.observations_skipped += 1
                continue
            self._drain_sensors()
            self._on_frame(obs)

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
        dr = self._dr_odometry  # every sample at once (dead reckoning); the filter's wait in the heap
        if name == "imu":
            dr.add_imu(sample.receipt_s, sample.heading_map_rad)
        elif name == "wheel":
            dr.add_wheel(sample.receipt_s, sample.speed_mps, sample.yaw_rate_rps)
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
                message = self.imu.on_imu(s.receipt_s, (s.quaternion_ijkr, s.heading_map_rad))
                if message:
                    logger.warning("%s", message)
            elif name == "wheel":
                self.odometry.add_wheel(s.receipt_s, s.speed_mps, s.yaw_rate_rps)
                if self._last_wheel_s is not None:
                    step_m = s.speed_mps * (s.receipt_s - self._last_wheel_s)
                    self.imu.on_wheel(step_m)
                    if health is not None:
                        health.on_motion(s.receipt_s, step_m, self._imu_heading(s.receipt_s))
                self._last_wheel_s = s.receipt_s
            else:
                if health is not None:
                    health.on_fix(s)
                if s.lat_deg is None or s.lon_deg is None or s.fix_quality == 0:
                    continue
                x, y = self.map.frame.to_xy(s.lon_deg, s.lat_deg)
                vx = vy = None
                if s.speed_mps is not None and s.course_deg is not None:
                    if self._gnss_convergence_rad is None:  # one value serves a whole block (< 1e-4 rad/km)
                        self._gnss_convergence_rad = self.map.frame.grid_convergence_rad(float(s.lon_deg),
                                                                                         float(s.lat_deg))
                    vx, vy = velocity_from_speed_course(s.speed_mps, s.course_deg, self._gnss_convergence_rad)
                self.odometry.add_gnss(s.receipt_s, float(x), float(y),
                                       None if vx is None else float(vx), None if vy is None else float(vy))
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
        heading = self._imu_heading(t)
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
                           lost.travel_since_start_m, self._imu_heading(obs.receipt_s))
        logger.warning("lost (%s): re-initialising over %s", verdict.reason or verdict.trigger, d.reason)
        self.restarts += 1
        self._initialize(d.area, d.reason, d.n_particles, d.source == "global", d.source, phase="after_frame",
                         frame=obs, origin_xy=(est.x_m, est.y_m) if est is not None else None)
        self.started_from = d.source

    def _source_now(self, t: float) -> str:
        sel = self.supervision.selector
        if sel is None or self.configured_source != "gnss":  # GNSS health decides for GNSS only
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
                dh = None
                if USES_IMU[self.odometry_source] and self.imu.usable(self._last_frame_s, t):
                    dh = self.odometry._imu_dheading(self._last_frame_s, t)
                distance = self._last_speed_mps * dt
                pf.predict(distance, dh or 0.0, dt, noise=DEFAULT_MOTION_NOISE[self.odometry_source],
                           noise_scale=3.0)
                self._note_source(t, "none", "no odometry source has data: the last speed")
        self._last_frame_s = t
        heading = self._imu_heading(t) if USES_IMU[self.odometry_source] else None
        pf.update(obs.xy_m, obs.width_m, obs.is_post, heading)
        self._after_update(pf, obs, distance)
        sup = self.supervision
        if sup.checkpointer is not None:
            trusted = sup.lost.trusted if sup.lost is not None else True
            sup.checkpointer.offer(self.pf.estimate(), self.odometry_source, trusted=trusted)
        self.frames += 1
        status = self._publish(obs)
        self._dr_restart(status, t)
        self.latency_ms.append((self._clock() - t) * 1e3)
        if len(self.latency_ms) > 5000:
            del self.latency_ms[:2500]
        if self.on_update is not None:
            self.on_update(status, self)
        return status

    def _imu_heading(self, t: float) -> float | None:
        """The IMU's map heading at `t` if it may be used then (fresh, not stuck), else None."""
        return self.odometry.imu_heading_at(t) if self.imu.usable(t, t) else None

    def _has_data(self, source: str, t0: float, t1: float) -> bool:
        return not USES_IMU[source] or self.imu.usable(t0, t1)

    def _increment(self, t0: float, t1: float):
        """(source, increment) for [t0, t1]: the chosen source's, else the first other source that
        has the interval (a stalled source is bridged, not dropped), else (source, None)."""
        inc = self.odometry.increment(self.odometry_source, t0, t1) \
            if self._has_data(self.odometry_source, t0, t1) else None
        if inc is not None:
            if self._bridging is not None:
                logger.info("odometry %s has data again", self.odometry_source)
                self._bridging = None
            self._note_source(t1, self.odometry_source, "")
            return self.odometry_source, inc
        for other in BRIDGE_ORDER:
            if other != self.odometry_source and other in self.bridge_sources and self._has_data(other, t0, t1):
                inc = self.odometry.increment(other, t0, t1)
                if inc is not None:
                    why = "IMU stuck" if self.imu.frozen and USES_IMU[self.odometry_source] else "no data"
                    if self._bridging != other:
                        logger.warning("odometry %s has no data for this frame (%s): bridging with %s",
                                       self.odometry_source, why, other)
                    self._bridging = other
                    self._note_source(t1, other, f"bridging {self.odometry_source} ({why})")
                    return other, Increment(inc.distance_m, inc.dheading_rad, max(inc.noise_scale, 2.0))
        if self._bridging is not None:
            self._bridging = None
        return self.odometry_source, None

    def _note_source(self, t: float, source: str, why: str) -> None:
        if source != self._step_source:
            self._step_source = source
            self.increment_sources.append((t, source, why))

    # -- dead reckoning while no frame comes -----------------------------------------------------
    def _dr_restart(self, status: ApplianceStatus, t: float) -> None:
        """After a step: dead reckoning, if it comes to that, starts from this estimate."""
        if status.x_m is None:
            self._dr = None
            return
        self._dr = dict(t=t, frame_t=t, x=status.x_m, y=status.y_m, h=status.heading_rad, sd_x=status.sd_x_m,
                        sd_y=status.sd_y_m, sd_h=status.sd_heading_rad, travel=0.0, status=status)

    def _dead_reckon(self, now: float) -> None:
        """No frame for DR_AFTER_S: carry the last estimate forward on odometry and publish it."""
        dr = self._dr
        if dr is None or self.pf is None or self.paused or now - dr["frame_t"] < DR_AFTER_S \
                or now - self._dr_published_s < DR_PERIOD_S:
            return
        inc = None
        used = ""
        for source in dict.fromkeys((self._step_source, self.odometry_source) + BRIDGE_ORDER):
            if source not in BRIDGE_NEEDS or (source != self.odometry_source and source not in self.bridge_sources):
                continue
            if USES_IMU[source] and (self.imu.frozen or self.imu.last_s is None):
                continue
            health = self.supervision.gnss_health
            if source == "gnss" and health is not None and not health.usable(now):
                continue
            inc = self._dr_odometry.increment(source, dr["t"], now)
            if inc is not None:
                used = source
                break
        if inc is None:
            return
        d, dh = inc.distance_m, inc.dheading_rad
        mid = dr["h"] + 0.5 * dh
        dx, dy = d * math.cos(mid), d * math.sin(mid)
        grow = DR_SD_FRAC * abs(d) + DR_SD_M_PER_SQRT_S * math.sqrt(max(0.0, now - dr["t"]))
        dr.update(t=now, x=dr["x"] + dx, y=dr["y"] + dy, h=(dr["h"] + dh + math.pi) % (2 * math.pi) - math.pi,
                  sd_x=math.hypot(dr["sd_x"], grow), sd_y=math.hypot(dr["sd_y"], grow),
                  sd_h=math.hypot(dr["sd_h"], 0.5 * abs(dh)), travel=dr["travel"] + abs(d))
        self._dr_published_s = now
        self.dead_reckoned += 1
        self._publish(None, dead_reckoning=(dr, used, now - dr["frame_t"]))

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

    def _publish(self, obs, dead_reckoning: tuple[dict, str, float] | None = None) -> ApplianceStatus:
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
        elif dead_reckoning is not None:
            dr, used, gap_s = dead_reckoning
            last = dr["status"]
            x, y, h = dr["x"], dr["y"], dr["h"]
            lon, lat = self.map.frame.to_lonlat(x, y)
            conv = self.map.frame.grid_convergence_rad(float(lon), float(lat))
            row, tree_id, along = self._place(x, y, h)
            fields.update(x_m=x, y_m=y, heading_rad=h, sd_x_m=dr["sd_x"], sd_y_m=dr["sd_y"],
                          sd_heading_rad=dr["sd_h"], lat_deg=float(lat), lon_deg=float(lon),
                          heading_true_deg=(90.0 - math.degrees(h - conv)) % 360.0, row=row, tree_id=tree_id,
                          along_row_m=along, converged=last.converged, n_particles=last.n_particles)
            state = "degraded"
            message = f"no usable camera frame for {gap_s:.1f} s: dead reckoning on {used} ({dr['travel']:.1f} m)"
            particles = _moved_particles(last, x, y, h)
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

    def _place(self, x: float, y: float, heading: float) -> tuple[int | None, int | None, float | None]:
        """(row, tree id, along the row) of a pose, as the filter's estimate places its own."""
        pf = self.pf
        if pf is None or not len(self.map):
            return None, None, None
        c, s = math.cos(heading), math.sin(heading)
        bx = x + c * pf.params.beside_offset_x_m - s * pf.params.beside_offset_y_m
        by = y + s * pf.params.beside_offset_x_m + c * pf.params.beside_offset_y_m
        obj = self.map.objects[int(pf.grid.query(np.array([bx]), np.array([by]))[0])]
        return obj.row, obj.id, float(self.map.row_axes[obj.row].along_m(np.array([[x, y]]))[0])

    def latency_summary(self) -> dict:
        lat = np.array(self.latency_ms[-2000:]) if self.latency_ms else np.array([np.nan])
        return {"frames": self.frames, "latency_ms_median": round(float(np.nanmedian(lat)), 1),
                "latency_ms_p95": round(float(np.nanpercentile(lat, 95)), 1)}


def _moved_particles(last: ApplianceStatus, x: float, y: float, h: float) -> tuple:
    """The last snapshot's particle sample moved with its estimate to (x, y, h)."""
    if not last.particles_xyh or last.x_m is None:
        return ()
    p = np.asarray(last.particles_xyh, float)
    dh = h - last.heading_rad
    c, s = math.cos(dh), math.sin(dh)
    ox, oy = p[:, 0] - last.x_m, p[:, 1] - last.y_m
    heading = (p[:, 2] + dh + math.pi) % (2 * math.pi) - math.pi
    moved = np.column_stack([x + c * ox - s * oy, y + s * ox + c * oy, heading])
    return tuple(map(tuple, moved.round(3).tolist()))


def _utc_from_fix(fix) -> float | None:
    """UNIX seconds of a fix: its RMC date plus its UTC seconds of the day, else today's date."""
    import datetime as dt

    try:
        day = dt.date.fromisoformat(fix.date_utc) if fix.date_utc else dt.datetime.now(dt.timezone.utc).date()
    except ValueError:
        return None
    midnight = dt.datetime(day.year, day.month, day.day, tzinfo=dt.timezone.utc).timestamp()
    return midnight + float(fix.device_time_s)
