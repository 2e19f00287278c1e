"""The appliance: assembles sensors, perception, the filter owner loop and the outputs from a config.

    app = Appliance.from_config_file("/etc/seetree/seetree.toml")
    app.start()
    app.wait(duration_s=None)      # until stop() (SIGTERM), the simulated drive's end, or a duration
    summary = app.stop()           # idempotent; every part is stopped even if one fails

Devices whose config says `source = "sim"` come from one simulated drive (`sim/rig.py`),
read by the same real drivers. With simulated devices the appliance also knows the truth,
and its live lines and summary give the error against it.
"""

from __future__ import annotations

import array
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from seetree_appliance.config import AppConfig, load_config
from seetree_appliance.errors import ConfigError, SeeTreeError
from seetree_appliance.localization.params import CameraView, FilterParams, StartArea
from seetree_appliance.runtime.owner import FilterOwner, Supervision
from seetree_appliance.runtime.perception_worker import CameraMount, PerceptionWorker
from seetree_appliance.runtime.status import ApplianceStatus, StatusHub
from seetree_appliance.sensors.thread import SampleQueue, SensorThread

logger = logging.getLogger("seetree.runtime")

QUEUE_SIZES = {"camera": 2, "gnss": 64, "imu": 512, "wheel": 512}
FIRST_FIX_WAIT_S = 5.0  # after the first frame, how long to wait for a GNSS fix before the configured area
SUCCESS_RADIUS_M = 0.5


def resident_mb() -> float:
    """This process's resident memory (MiB), from /proc (0 where there is none)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


def simulated_rig(orchard_map, cfg: AppConfig, devices: tuple[str, ...]):
    """The simulated devices of the config's `[simulation]` drive (devices=(): the drive alone,
    its truth for tools/replay_truth.py). ValueError where start_s is past the drive's end."""
    from seetree_appliance.sim.config import SimConfig
    from seetree_appliance.sim.rig import SimulatedRig

    base = SimConfig.default()
    cam = cfg.camera
    # The simulated camera sits where the config says the real one does.
    sim_cam = replace(base.camera, mount_x_m=cam.lever_arm_x_m, mount_y_m=cam.lever_arm_y_m,
                      mount_yaw_deg=cam.yaw_deg, fps=float(cam.fps))
    sim = cfg.simulation
    return SimulatedRig.from_map(orchard_map, seed=sim.seed, sim_config=replace(base, camera=sim_cam),
                                 camera_preset=f"{cam.width_px}x{cam.height_px}@{cam.fps}", devices=devices,
                                 drive=sim.drive, row_lead_m=sim.row_lead_m, next_row_m=sim.next_row_m,
                                 serpentine_rows=sim.serpentine_rows, start_s=sim.start_s)


class Appliance:
    def __init__(self, cfg: AppConfig, source: str = "<config>", *, clock: Callable[[], float] = time.monotonic,
                 emit: Callable[[str], None] | None = None, print_interval_s: float = 1.0) -> None:
        from seetree_appliance.orchard.importers import load_any

        self.cfg = cfg
        self.source = source
        self._clock = clock
        self.emit = emit
        self.print_interval_s = print_interval_s
        self.map = load_any(cfg.map.path)
        self._segmenter = self._load_segmenter()  # before the simulated drive: a bad model is refused in seconds
        self.hub = StatusHub()
        self._stopped = False
        self._stop_event = threading.Event()
        self.rig = self._build_rig()
        self.threads = self._build_sensor_threads()
        self.mount = CameraMount(cfg.camera.lever_arm_x_m, cfg.camera.lever_arm_y_m, math.radians(cfg.camera.yaw_deg))
        self.observations = SampleQueue(8)
        self.perception = self._build_perception()
        self.owner = self._build_owner()
        # For the summary, in constant memory per estimate (the appliance runs for days): the first
        # convergence, and the errors against the simulated truth from then on (8 bytes each).
        self.first_converged: tuple[float, float | None] | None = None  # (t, error)
        self.errors_after_convergence = array.array("d")
        self.rss_mb: list[tuple[float, float]] = []  # (t since start, resident MiB), once a second
        self._last_print_s = -1e9
        self._t0: float | None = None
        self.hub.subscribe(self._on_status)
        self._build_systemd()
        self.outputs: list[tuple[str, Any]] = []
        if cfg.nmea_output.enabled:
            from seetree_appliance.outputs.nmea_server import NmeaServer

            self.outputs.append(("NMEA server", NmeaServer(self.hub, cfg.nmea_output)))
        self.display = None
        if cfg.http_output.enabled:
            from seetree_appliance.outputs.status_http import StatusHttpServer

            http = StatusHttpServer(self.hub, cfg.http_output)
            self.outputs.append(("HTTP status", http))
            if self.rig is not None:  # simulated devices only: the truth the fault suite measures against
                from seetree_appliance.outputs.status_http import SIM_TRUTH_PATH, sim_truth_route

                http.add_route(SIM_TRUTH_PATH, sim_truth_route(self.hub, self.sim_truth_at))
            if cfg.display.enabled:
                from seetree_appliance.display.context import DisplayContext
                from seetree_appliance.display.server import Display
                from seetree_appliance.display.web import TokenAuth

                ctx = DisplayContext(self.hub, self.map, cfg, source if os.path.isfile(source) else None,
                                     TokenAuth(cfg.display.token), owner=self.owner, perception=self.perception)
                self.display = Display(ctx, cfg.display).register(http)
        self.recorder = None
        if cfg.recording.enabled:
            from seetree_appliance.runtime.recorder import Recorder

            self.recorder = Recorder(cfg.recording.directory, cfg.recording,
                                     metadata=recording_metadata(cfg, source, self._assembled_s))

    @classmethod
    def from_config_file(cls, path: str, **kwargs) -> "Appliance":
        return cls(load_config(path), path, **kwargs)

    # -- assembly --------------------------------------------------------------------------
    def _sim_devices(self) -> tuple[str, ...]:
        c = self.cfg
        pairs = (("camera", c.camera.source), ("gnss", c.gnss.source), ("imu", c.imu.source), ("wheel", c.wheel.source))
        return tuple(name for name, src in pairs if src == "sim")

    def _build_rig(self):
        devices = self._sim_devices()
        if not devices:
            return None
        try:
            return simulated_rig(self.map, self.cfg, devices)
        except ValueError as exc:  # start_s past the drive's end
            raise ConfigError(self.source, str(exc), section="simulation", key="start_s") from None

    def _build_sensor_threads(self) -> dict[str, SensorThread]:
        c = self.cfg
        sim = self.rig.driver_sources() if self.rig is not None else {}
        sources: dict[str, Any] = {}
        if c.camera.source == "realsense":
            from seetree_appliance.sensors.realsense import RealSenseSource

            sources["camera"] = RealSenseSource(f"{c.camera.width_px}x{c.camera.height_px}@{c.camera.fps}",
                                                serial=c.camera.serial or None)
        if c.gnss.source == "serial":
            from seetree_appliance.sensors.gnss_nmea import GnssNmeaSource

            sources["gnss"] = GnssNmeaSource(c.gnss.device, c.gnss.baud)
        if c.imu.source == "bno085":
            from seetree_appliance.sensors.bno08x import Bno08xSource

            sources["imu"] = Bno08xSource.from_config(c.imu)
        if c.wheel.source in ("udp", "serial"):
            from seetree_appliance.sensors.wheel import WheelSource

            sources["wheel"] = WheelSource(c.wheel.url)
        sources.update(sim)
        if "camera" not in sources:
            raise ConfigError(self.source, "the appliance needs a camera", section="camera", key="source")
        return {name: SensorThread(src, queue_size=QUEUE_SIZES[name]) for name, src in sources.items()}

    def _load_segmenter(self):
        from seetree_appliance.perception import Segmenter, SegmenterConfig

        p = self.cfg.perception
        providers = tuple(s.strip() for s in p.providers.split(",") if s.strip())
        return Segmenter(p.model, SegmenterConfig(providers=providers, source=self.source))

    def _build_perception(self) -> PerceptionWorker:
        p = self.cfg.perception
        segmenter = self._segmenter
        vo = None if p.visual_odometry == "none" else p.visual_odometry
        if self.cfg.localization.odometry == "visual" and vo is None:
            raise ConfigError(self.source, "odometry = visual needs [perception] visual_odometry = orb or sift",
                              section="localization", key="odometry")
        return PerceptionWorker(self.threads["camera"].queue, self.observations, self.mount, segmenter,
                                visual_odometry=vo, clock=self._clock, width_settings=self.cfg.width_pipeline)

    def _build_owner(self) -> FilterOwner:
        odometry = self.cfg.localization.odometry
        needed = {"wheel": ("wheel",), "wheel_imu": ("wheel", "imu"), "gnss": ("gnss", "imu"),
                  "visual": ("imu",)}[odometry]
        missing = [n for n in needed if n not in self.threads]
        if missing:
            raise ConfigError(self.source, f"odometry = {odometry} needs {', '.join(missing)}, which is off",
                              section="localization", key="odometry")
        factory = filter_factory(self.map, self.cfg)
        # Build the view table (seconds on a big map) and compile the filter's numba kernels (seconds
        # on a fresh install, holding the GIL) now, before the watchdog starts, not in the loop's
        # first frame, where they stalled every thread's heartbeat and the watchdog's pings.
        warm = factory(odometry, 0)
        xy = self.map.xy_m
        # A point well clear of every trunk (initialize keeps particles 0.8 m from them).
        cx, cy = float(xy[:, 0].mean()), float(xy[:, 1].mean())
        around = np.stack(np.meshgrid(np.linspace(-5, 5, 41), np.linspace(-5, 5, 41)), -1).reshape(-1, 2) + (cx, cy)
        cx, cy = around[int(np.argmax(warm.grid.distance_m(around[:, 0], around[:, 1])))]
        for side_m in (2.0, 0.2):  # a spread cloud, then a converged one (the convergence and core paths)
            warm.initialize(StartArea(float(cx), float(cy), side_m, side_m), 2000)
            if warm.n_particles == 0:
                break
            warm.predict(0.05, 0.001, 0.1)
            warm.update(np.array([[0.0, -1.2]]), np.array([0.07]), np.array([False]), 0.0)
            warm.resample()
            warm.check_convergence()
            warm.estimate()
        queues = {name: t.queue for name, t in self.threads.items() if name != "camera"}
        required = ("camera",) + needed
        # Simulated: the filter's seeds follow the simulation seed (repeatable demo runs); real
        # devices: fresh entropy. Either way each filter's seed is recorded (FilterEvent).
        seed = self.cfg.simulation.seed if self.rig is not None else None
        return FilterOwner(self.map, factory, odometry, self.hub, self.observations, queues, self.sensor_stats,
                           self._supervision(odometry), required_sensors=required, clock=self._clock,
                           filter_seed=seed)

    def _supervision(self, odometry: str) -> Supervision:
        from seetree_appliance.runtime.checkpoint import Checkpointer
        from seetree_appliance.runtime.startup import LostDetector

        c = self.cfg
        self._assembled_s = self._clock()  # the selector's time zero (replay builds its own from it)
        health, selector = gnss_supervision(self.map, c, tuple(self.threads), odometry, self._assembled_s)
        return Supervision(c.startup, LostDetector(c.startup, seed=c.simulation.seed),
                           Checkpointer(self.map, c.checkpoint), health, selector,
                           gnss_enabled="gnss" in self.threads, first_fix_wait_s=FIRST_FIX_WAIT_S)

    def _build_systemd(self) -> None:
        """READY=1 once the camera and an odometry source deliver (`readiness`), STATUS= per snapshot,
        and the watchdog."""
        from seetree_appliance.runtime.watchdog import SystemdNotifier, Watchdog, ages_from_stats, status_subscriber

        self.notifier = SystemdNotifier(status_min_interval_s=self.cfg.watchdog.status_min_interval_s,
                                        clock=self._clock)
        self.hub.subscribe(status_subscriber(self.notifier))
        self.watchdog = Watchdog(self.notifier, self.cfg.watchdog, lambda: self.owner.heartbeat_s,
                                 ages_from_stats(self.sensor_stats),
                                 checks=(lambda: f"filter loop failed: {self.owner.error}" if self.owner.error else None,),
                                 clock=self._clock)
        self.ready_sent = False
        # Fault injection for the tests and the fault suite: the filter loop hangs after N seconds.
        hang = os.environ.get("SEETREE_FAULT_HANG_LOOP_AFTER_S")
        self._hang_after_s = float(hang) if hang else None

    def readiness(self) -> tuple[bool, list[str]]:
        """(ready, sensors that have sent nothing yet). Ready once the camera and the sensors of
        one odometry source the filter loop can use (the configured one or a bridge) deliver: a
        sensor that never answers (an IMU wired wrong, a GNSS without a sky) must not keep the
        appliance from coming up; the loop bridges it and picks it up when it answers."""
        from seetree_appliance.runtime.owner import BRIDGE_NEEDS

        delivered = {n for n, t in self.threads.items() if t.stats()["samples"] > 0}
        silent = [n for n in self.threads if n not in delivered]
        needs = dict(BRIDGE_NEEDS, visual=("imu",))
        sources = (self.cfg.localization.odometry,) + self.owner.bridge_sources
        odometry_up = any(all(n in delivered for n in needs[s]) for s in sources if s in needs)
        return "camera" in delivered and odometry_up, silent

    def _check_ready(self) -> None:
        if self.ready_sent:
            return
        ready, silent = self.readiness()
        if ready:
            self.ready_sent = True
            also = f"; no data yet from {', '.join(silent)}" if silent else ""
            up = ", ".join(n for n in self.threads if n not in silent)
            self.notifier.ready(f"sensors up ({up}){also}; localizing")
            logger.info("the camera and odometry deliver: READY=1%s", also)

    def sensor_stats(self) -> dict[str, dict]:
        return {name: t.stats() for name, t in self.threads.items()}

    # -- running ---------------------------------------------------------------------------
    def start(self) -> "Appliance":
        if self.recorder is not None:
            self.recorder.start()
            # The camera's frames come through the perception worker: the frames it processed
            # (what replay needs), not the ones it skipped for a newer one.
            self.recorder.attach([t for n, t in self.threads.items() if n != "camera"], self.hub)
            self.perception.on_frame = self.recorder.record
            self.owner.record = self.recorder.record
        for name, server in self.outputs:
            server.start()
            logger.info("%s on %s:%d", name, *server.address)
        if self.display is not None:
            self.display.announce(self.emit)
        if self.rig is not None:
            self.rig.start()
            # The simulated drive's time zero is the devices' (after the camera's warm-up render,
            # which takes seconds on a cold numba cache), in this app's clock.
            self._t0 = self._clock() - (time.monotonic() - self.rig.started_s)
        else:
            self._t0 = self._clock()
        for t in self.threads.values():
            t.start()
        self.perception.start()
        self.owner.start()
        self.watchdog.start()
        logger.info("appliance started: map %s (%d objects), odometry %s, devices %s%s", self.cfg.map.path,
                    len(self.map), self.cfg.localization.odometry, ", ".join(self.threads),
                    f" (simulated: {', '.join(self._sim_devices())})" if self.rig is not None else "")
        return self

    def request_stop(self) -> None:
        """From a signal handler or another thread: `wait` returns soon after."""
        self._stop_event.set()

    def drive_remaining_s(self) -> float | None:
        if self.rig is None or self._t0 is None:
            return None
        return self.rig.run.truth.duration_s - self.rig.start_s - (self._clock() - self._t0)

    def wait(self, duration_s: float | None = None) -> None:
        """Until request_stop(), `duration_s`, or (simulated) the end of the drive."""
        while not self._stop_event.wait(0.2):
            self._check_ready()
            t = self._clock() - (self._t0 or self._clock())
            if not self.rss_mb or t - self.rss_mb[-1][0] >= 1.0:
                self.rss_mb.append((t, resident_mb()))
                if len(self.rss_mb) > 7200:  # two hours at 1 Hz: keep the first reading and the last hour
                    del self.rss_mb[1:3601]
            if self._hang_after_s is not None and self._clock() - (self._t0 or 0.0) >= self._hang_after_s:
                if not self.owner.hang.is_set():
                    logger.warning("fault injection: the filter loop hangs now")
                    self.owner.hang.set()
            if self.owner.error is not None:
                raise SeeTreeError(f"the filter loop failed: {self.owner.error}")
            elapsed = self._clock() - (self._t0 or self._clock())
            if duration_s is not None and elapsed >= duration_s:
                return
            remaining = self.drive_remaining_s()
            if remaining is not None and remaining <= 0.5:
                return

    def stop(self) -> dict:
        """Stop everything (idempotent; every part even if one fails) and return the summary."""
        if self._stopped:
            return self.summary()
        self._stopped = True
        self.notifier.stopping()
        problems = []
        for name, stop in (("watchdog", self.watchdog.stop),
                           ("display", self.display.close if self.display is not None else (lambda: True)),
                           *((n, o.stop) for n, o in self.outputs),
                           ("filter loop", self.owner.stop), ("perception", self.perception.stop),
                           *((f"sensor {n}", t.stop) for n, t in self.threads.items()),
                           ("recorder", (lambda: self.recorder.close(timeout_s=3.0)) if self.recorder else (lambda: True)),
                           ("simulated devices", (self.rig.stop if self.rig is not None else (lambda: True)))):
            try:
                if stop() is False:
                    problems.append(f"{name} did not stop in time")
            except Exception as exc:  # keep stopping the rest; report after
                problems.append(f"{name}: {exc}")
        for p in problems:
            logger.warning("shutdown: %s", p)
        return self.summary()

    # -- truth (simulated devices only), live lines, summary --------------------------------
    def truth_xy_at(self, t_s: float) -> tuple[float, float] | None:
        truth = self.sim_truth_at(t_s)
        return None if truth is None else (truth["x_m"], truth["y_m"])

    def sim_truth_at(self, t_s: float) -> dict | None:
        """The simulated vehicle at monotonic time `t_s` (drive time, x, y, heading), None without a
        simulated drive or before start."""
        if self.rig is None or self._t0 is None:
            return None
        drive_t = self.rig.start_s + max(0.0, t_s - self._t0)
        s = self.rig.run.truth.sample(np.array([drive_t]))
        return {"drive_time_s": drive_t, "x_m": float(s["x_m"][0]), "y_m": float(s["y_m"][0]),
                "heading_rad": float(s["heading_rad"][0])}

    def _on_status(self, status: ApplianceStatus) -> None:
        err = None
        now = self._clock()
        if status.x_m is not None:
            truth = self.truth_xy_at(now)
            if truth is not None:
                err = math.hypot(status.x_m - truth[0], status.y_m - truth[1])
            if self.first_converged is None and status.converged:
                self.first_converged = (now, err)
            if self.first_converged is not None and err is not None:
                self.errors_after_convergence.append(err)
        if self.emit is not None and now - self._last_print_s >= self.print_interval_s:
            self._last_print_s = now
            t = now - (self._t0 or now)
            if status.x_m is None:
                self.emit(f"t={t:6.1f} s  {status.status_line}")
            else:
                where = f"row {status.row} tree {status.tree_id}" if status.converged else "not converged"
                e = f"  error {err:5.2f} m" if err is not None else ""
                self.emit(f"t={t:6.1f} s  {status.state:10s} x={status.x_m:8.2f} y={status.y_m:8.2f} "
                          f"sd={max(status.sd_x_m, status.sd_y_m):5.2f} m  {where}{e}  "
                          f"particles {status.n_particles}")

    def stats_line(self) -> dict:
        """The once-a-second key=value line (logs.StatsLine)."""
        s = self.hub.latest()
        out: dict[str, Any] = {"state": self.owner.state, "frames": self.owner.frames,
                               "particles": s.n_particles if s else 0,
                               "row": s.row if s and s.converged else "-", "tree": s.tree_id if s and s.converged else "-",
                               "odometry": self.owner.odometry_source,
                               "perception_ms": self.perception.stats()["ms_median"],
                               "rss_mb": round(resident_mb(), 1)}
        for name, st in self.sensor_stats().items():
            out[f"{name}_hz"] = st["rate_hz"]
            out[f"{name}_err"] = st["errors"]
            out[f"{name}_queue"] = len(self.threads[name].queue)
        out["observations_queue"] = len(self.observations)
        out["observations_skipped"] = self.owner.observations_skipped
        out["pending_samples"] = len(self.owner._pending)
        latency = self.owner.latency_ms[-15:]  # about the last second's frames
        out["latency_ms"] = round(max(latency), 1) if latency else "-"
        if self.recorder is not None:
            out.update({f"rec_{k}": v for k, v in self.recorder.brief_stats().items()})
        return out

    def summary(self) -> dict:
        out: dict[str, Any] = {"frames": self.owner.frames, "state": self.owner.state,
                               "started_from": self.owner.started_from, **self.owner.latency_summary(),
                               "perception": self.perception.stats(),
                               "recording": self.recorder.stats() if self.recorder is not None else None,
                               "sensors": {n: {k: s[k] for k in ("samples", "rate_hz", "errors", "drops")}
                                           for n, s in self.sensor_stats().items()}}
        out["queues"] = {n: len(t.queue) for n, t in self.threads.items()} | {"observations": len(self.observations)}
        out["observations_skipped"] = self.owner.observations_skipped
        if self.rss_mb:
            warm = [m for t, m in self.rss_mb if t >= 30.0] or [m for _, m in self.rss_mb]
            out["rss_mb"] = {"after_30_s": round(warm[0], 1), "end": round(warm[-1], 1), "max": round(max(warm), 1)}
        if self.first_converged is not None and self._t0 is not None:
            t_conv = self.first_converged[0]
            out["time_to_convergence_s"] = round(t_conv - self._t0, 2)
            if self.rig is not None:
                truth = self.rig.run.truth.sample(np.array([self.rig.start_s + t_conv - self._t0]))
                out["distance_to_convergence_m"] = round(float(truth["distance_m"][0]), 2)
            errs = np.array(self.errors_after_convergence, dtype=np.float64)  # a copy: the list grows on
            if errs.size:
                out.update(error_at_convergence_m=round(float(errs[0]), 3),
                           error_after_convergence_p95_m=round(float(np.percentile(errs, 95)), 3),
                           error_after_convergence_median_m=round(float(np.median(errs)), 3),
                           within_radius_after_convergence=round(float(np.mean(errs <= SUCCESS_RADIUS_M)), 3),
                           final_error_m=round(float(errs[-1]), 3))
        return out


# -- assembly shared with `seetree replay` ----------------------------------------------------------
def filter_params_for(cfg: AppConfig, odometry: str) -> FilterParams:
    cam = cfg.camera
    view = replace(CameraView(), mount_x_m=cam.lever_arm_x_m, mount_y_m=cam.lever_arm_y_m,
                   mount_yaw_rad=math.radians(cam.yaw_deg), max_depth_m=cam.max_depth_m)
    return FilterParams.for_odometry(odometry, camera=view, particle_density_per_m2=cfg.startup.particle_density_per_m2)


def filter_factory(orchard_map, cfg: AppConfig) -> Callable[[str, int], Any]:
    """(odometry source, seed) -> a new ParticleFilter; the grid and view table are built once."""
    from seetree_appliance.localization.filter import ParticleFilter
    from seetree_appliance.orchard.nearest import GridIndex

    grid = GridIndex.build(orchard_map.xy_m)
    shared: dict[str, Any] = {}

    def factory(source: str, seed: int) -> ParticleFilter:
        pf = ParticleFilter(orchard_map, filter_params_for(cfg, source), np.random.default_rng(seed),
                            grid=grid, view_table=shared.get("view"))
        shared["view"] = pf.view_table  # the view table depends only on the map and the camera
        return pf

    return factory


def gnss_supervision(orchard_map, cfg: AppConfig, sensors: tuple[str, ...], odometry: str, now_s: float):
    """(GnssHealth or None, OdometrySelector or None) for the sensors that are on."""
    from seetree_appliance.runtime.gnss_health import GnssHealth, OdometrySelector

    if "gnss" not in sensors:
        return None, None
    health = GnssHealth(orchard_map.frame, cfg.gnss_health)
    # Whenever GNSS is on: the display may switch the odometry to GNSS, which must then fall back
    # to the next source while GNSS is unhealthy too (the owner asks it only while GNSS is configured).
    selector = OdometrySelector(health, cfg.gnss_health)
    selector.set_available("wheel_imu", "wheel" in sensors and "imu" in sensors, now_s, "needs wheel and IMU")
    selector.set_available("wheel", "wheel" in sensors, now_s, "needs wheel odometry")
    selector.set_available("visual", cfg.perception.visual_odometry != "none" and "imu" in sensors,
                           now_s, "needs [perception] visual_odometry and the IMU")
    return health, selector


def file_sha256(path: str) -> str:
    """fileio.file_sha256, or "" when the file cannot be read (the recording's metadata says so)."""
    from seetree_appliance.fileio import file_sha256 as digest

    try:
        return digest(path)
    except OSError:
        return ""


def recording_metadata(cfg: AppConfig, source: str, assembled_s: float) -> dict[str, str]:
    """What `seetree replay` needs besides the samples: the config as run, and the map and model it used."""
    try:
        with open(source, encoding="utf-8") as fh:
            config_text = fh.read()
    except OSError:
        config_text = ""
    return {"config_path": source, "config_toml": config_text, "map_path": cfg.map.path,
            "map_sha256": file_sha256(cfg.map.path), "model_path": cfg.perception.model,
            "model_sha256": file_sha256(cfg.perception.model), "assembled_monotonic_s": repr(float(assembled_s))}
