"""A simulated D435: a pyrealsense2 software_device fed with rendered frames of a simulated drive.

    sim = SimulatedD435.from_map(orchard_map, seed=3, preset="848x480@15").start()
    source = RealSenseSource("848x480@15", device_factory=sim.device)   # the real driver
    ...
    sim.unplug(); sim.replug()        # removal: frames stop, device() is None, then a new device
    sim.pause_frames(); sim.resume_frames()   # still attached, but no frames (a stalled stream)
    sim.corrupt_next(3, "truncated")  # the next 3 framesets cut short ("garbled": a band of noise)
    sim.cover_lens("dark"); sim.uncover_lens()    # a hand or the night ("blank": mud, a cap, glare)
    sim.stop()                        # joins its threads
    sim.sent[frame_number]            # what was sent: drive time, pose, CRC-32 of rgb and depth
    sim.expected(frame_number)        # re-rendered (rgb, depth_mm) of that frame, bit-exact

The device has a "Stereo Module" with one z16 depth stream and an "RGB Camera" with one rgb8
colour stream, both at the preset's size and rate, both with the renderer's intrinsics
(`rs.intrinsics` fx, fy, ppx, ppy; no distortion), and identity extrinsics between them: the
renderer draws depth registered to colour. The depth sensor has a read-only `depth_units`
option (0.001 m), which `get_depth_scale()` reads, as a D435's does.

Frame n (n = 1, 2, ...) shows the camera pose at drive time `start_s + (n - 1) / fps` and is
due at `t0 + (n - 1) / fps` on the injected clock (t0 = start(); the clock must run in real
seconds, as the waits between frames do). A render thread draws up to
`prerender` frames ahead (the renderer takes ~30 ms of the 67 ms of a 15 fps frame on one
core, more when the cores are shared); a feed thread waits for each frame's due time and
injects depth then colour with the same frame number, timestamp (ms, drive time from
start_s, hardware-clock domain), so that the pipeline's syncer pairs them. A frame whose due
time has passed by more than one period before it was rendered is skipped (counted in
`late_skipped`), as a camera drops frames; frame numbers stay on the drive clock. While
unplugged nothing is rendered or sent, and the numbers of the frames not sent are missing.

The driver attaches it with `pipeline.set_device(sim.device())` (see sensors/realsense.py for
why a context does not work). `unplug()` stops the feed and forgets the device, as a pulled
cable does; `replug()` makes a new software device (a replugged camera is a new device to the
SDK) and feeds it from the frame due now.

Faults the device itself can have, for the fault suite (selftest/faults.py), all applied by
the feed thread to what it injects, so that the real driver sees them:

- `pause_frames()` / `resume_frames()`: the device stays attached (`device()` unchanged) but
  sends nothing, as a stream that stalls; frame numbers stay on the drive clock, so the first
  frame after `resume_frames()` jumps ahead.
- `corrupt_next(n, how)`: the next `n` framesets are damaged: "truncated" (both buffers cut
  short at a row between 30 % and 80 % of the height, the rest of the buffer zeros, as a
  transfer that ended early; the SDK itself must get a whole buffer: a short one makes it read
  past the end and crash), or "garbled" (a band of 25 % to 60 % of the rows of both buffers
  replaced by random bytes).
- `cover_lens(kind)` / `uncover_lens()`: "dark" (a hand over the camera, or the night: colour
  a few levels above black, no depth) or "blank" (mud, a cap or glare: colour a flat light
  grey, no depth).

`sent[n].fault` says which of these the frame carried ("", "truncated", "garbled", "dark",
"blank"); its CRCs are of what was sent.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from seetree_appliance.sensors.realsense import CameraPreset, camera_preset
from seetree_appliance.sim.config import CameraConfig, SimConfig
from seetree_appliance.sim.render import CameraPose, RenderConfig, Renderer, Scene
from seetree_appliance.sim.sensors import camera_poses
from seetree_appliance.sim.trajectory import Trajectory

logger = logging.getLogger("seetree.sim.realsense")
SENT_KEEP_FRAMES = 900  # the frames of the last minute at 15 fps (tests look frames up by number)
CORRUPTIONS = ("truncated", "garbled")
LENS_COVERS = ("dark", "blank")

DEPTH_UNITS_M = 0.001
SERIAL = "SIM-D435-0001"


def frame_crc(a: np.ndarray) -> int:
    """CRC-32 of an image's bytes (C order): what `sent` records for each stream."""
    return zlib.crc32(np.ascontiguousarray(a).data)


@dataclass(frozen=True)
class SentFrame:
    frame_number: int
    drive_time_s: float
    timestamp_ms: float
    sent_s: float  # clock when injected
    pose: CameraPose
    rgb_crc: int
    depth_crc: int
    fault: str = ""  # "", or the corruption or lens cover this frame carried


class SimulatedD435:
    """A software D435 streaming a rendered drive in real time (see the module docstring)."""

    def __init__(self, scene: Scene, trajectory: Trajectory, *, preset: str | CameraPreset = "848x480@15",
                 camera: CameraConfig | None = None, lighting: str = "sun", camera_height_m: float = 0.6,
                 start_s: float = 0.0, seed: int = 0, clock: Callable[[], float] = time.monotonic,
                 prerender: int = 8, serial: str = SERIAL, render_threads: int | None = None) -> None:
        self.preset = camera_preset(preset)
        # One render thread keeps up with 15 fps at 848x480 (30 fps on one core, docs/performance.md)
        # and leaves the other core to the appliance the camera feeds: a real camera costs its host
        # nothing. Faster presets render on every core.
        self.render_threads = render_threads if render_threads is not None else (1 if self.preset.fps <= 15 else 0)
        self.camera = camera or CameraConfig()
        self.config = RenderConfig.from_presets(self.preset.size_name, lighting, self.camera,
                                                camera_height_m=camera_height_m)
        self.scene = scene
        self.trajectory = trajectory
        self.start_s = start_s
        self.seed = seed
        self.serial = serial
        self._clock = clock
        self._prerender = max(1, prerender)
        self._renderer = Renderer(scene, self.config)
        self._check_renderer: Renderer | None = None  # for expected(): Renderer keeps scratch buffers
        self._lock = threading.Lock()
        self._device = None
        self._sensors: tuple[Any, Any, Any, Any] | None = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._t0: float | None = None
        self.sent: dict[int, SentFrame] = {}
        self.late_skipped = 0
        self.events: list[tuple[str, float]] = []  # ("start" | "unplug" | "replug" | "stop", clock)
        self.render_ms: list[float] = []
        self.error: BaseException | None = None
        # faults (see the module docstring); read by the feed thread under _lock
        self._paused = False
        self._corrupt: list[str] = []
        self._lens = ""
        self.paused_skipped = 0  # frames not sent while paused
        self.faults_sent = {k: 0 for k in CORRUPTIONS + LENS_COVERS}

    @classmethod
    def from_map(cls, orchard_map, seed: int = 0, *, alley: int | None = None, direction: int = 1,
                 sim_config: SimConfig | None = None, **kwargs) -> "SimulatedD435":
        """A row traversal of `orchard_map`'s simulated world (an interior alley by default)."""
        from seetree_appliance.sim.trajectory import row_traversal
        from seetree_appliance.sim.world import World

        sim_config = sim_config or SimConfig.default()
        r_world, r_scene, r_traj = np.random.default_rng(seed).spawn(3)
        world = World.from_map(orchard_map, sim_config, r_world)
        scene = Scene.from_world(world, r_scene)
        if alley is None:
            alleys = world.interior_alleys or tuple(range(world.n_alleys))
            alley = alleys[len(alleys) // 2]
        traj = row_traversal(world, alley, direction, r_traj)
        kwargs.setdefault("camera", sim_config.camera)
        return cls(scene, traj, seed=seed, **kwargs)

    # -- the device -------------------------------------------------------------------------
    def intrinsics(self):
        import pyrealsense2 as rs

        intr = self.config.intrinsics
        i = rs.intrinsics()
        i.width, i.height = intr.width_px, intr.height_px
        i.fx, i.fy, i.ppx, i.ppy = intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px
        i.model = rs.distortion.none
        i.coeffs = [0.0] * 5
        return i

    def _make_device(self):
        import pyrealsense2 as rs

        p = self.preset
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, "Simulated Intel RealSense D435")
        dev.register_info(rs.camera_info.serial_number, self.serial)
        dev.register_info(rs.camera_info.firmware_version, "sim")
        dev.register_info(rs.camera_info.usb_type_descriptor, "3.2")
        depth_sensor = dev.add_sensor("Stereo Module")
        colour_sensor = dev.add_sensor("RGB Camera")
        profiles = []
        for uid, (sensor, stream, fmt, bpp) in enumerate(((depth_sensor, rs.stream.depth, rs.format.z16, 2),
                                                          (colour_sensor, rs.stream.color, rs.format.rgb8, 3))):
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid = stream, 0, uid
            vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = p.width_px, p.height_px, p.fps, bpp, fmt
            vs.intrinsics = self.intrinsics()
            profiles.append(sensor.add_video_stream(vs, True))
        depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
        extr = rs.extrinsics()
        extr.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        extr.translation = [0.0, 0.0, 0.0]
        profiles[0].register_extrinsics_to(profiles[1], extr)
        dev.create_matcher(rs.matchers.default)
        return dev, (depth_sensor, profiles[0].as_video_stream_profile(),
                     colour_sensor, profiles[1].as_video_stream_profile())

    def device(self):
        """The software device while plugged in, else None (the driver's `device_factory`)."""
        with self._lock:
            return self._device

    @property
    def plugged(self) -> bool:
        return self.device() is not None

    # -- control ----------------------------------------------------------------------------
    def start(self) -> "SimulatedD435":
        if self._t0 is not None:
            raise RuntimeError("simulated D435 already started")
        self._render(self._renderer, 1)  # warm up (numba kernel load) before the clock starts
        self._t0 = self._clock()
        self.events.append(("start", self._t0))
        self._plug()
        return self

    @property
    def clock_zero_s(self) -> float | None:
        """The clock reading at which frame 1 (drive time start_s) was due; None before start()."""
        return self._t0

    def unplug(self) -> None:
        """Pull the cable: stop the feed and forget the device (the driver sees frames stop)."""
        self._halt()
        with self._lock:
            self._device, self._sensors = None, None
        self.events.append(("unplug", self._clock()))

    def replug(self) -> None:
        """Plug a (new) device back in and stream from the frame due now."""
        if self._t0 is None:
            raise RuntimeError("start() the simulated D435 first")
        if self.plugged:
            return
        self.events.append(("replug", self._clock()))
        self._plug()

    def pause_frames(self) -> None:
        """The camera stays attached but sends no frames until `resume_frames()`."""
        with self._lock:
            self._paused = True
        self.events.append(("pause", self._clock()))

    def resume_frames(self) -> None:
        with self._lock:
            self._paused = False
        self.events.append(("resume", self._clock()))

    def corrupt_next(self, n: int = 1, how: str = "truncated") -> None:
        """Damage the next `n` framesets sent: "truncated" or "garbled" (module docstring)."""
        if how not in CORRUPTIONS:
            raise ValueError(f"unknown corruption {how!r}; use one of {', '.join(CORRUPTIONS)}")
        with self._lock:
            self._corrupt.extend([how] * int(n))

    def cover_lens(self, kind: str = "dark") -> None:
        """Every frame from now on shows a covered lens: "dark" or "blank", until `uncover_lens()`."""
        if kind not in LENS_COVERS:
            raise ValueError(f"unknown lens cover {kind!r}; use one of {', '.join(LENS_COVERS)}")
        with self._lock:
            self._lens = kind
        self.events.append((f"cover {kind}", self._clock()))

    def uncover_lens(self) -> None:
        with self._lock:
            self._lens = ""
        self.events.append(("uncover", self._clock()))

    def _fault_for_next(self) -> tuple[bool, str]:
        """(paused, fault) for the frame about to be sent; takes one pending corruption."""
        with self._lock:
            if self._paused:
                return True, ""
            if self._lens:
                return False, self._lens
            return False, self._corrupt.pop(0) if self._corrupt else ""

    def _damaged(self, n: int, fault: str, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The frame's buffers as the fault makes them (new arrays; the rendered ones are kept)."""
        rng = np.random.default_rng([self.frame_seed(n), 7])
        h = rgb.shape[0]
        if fault == "dark":
            return rng.integers(0, 9, rgb.shape, dtype=np.uint8), np.zeros_like(depth)
        if fault == "blank":
            return rng.integers(222, 229, rgb.shape, dtype=np.uint8), np.zeros_like(depth)
        rgb, depth = rgb.copy(), depth.copy()
        if fault == "truncated":
            cut = int(rng.integers(int(0.3 * h), int(0.8 * h)))
            rgb[cut:] = 0
            depth[cut:] = 0
        elif fault == "garbled":
            rows = int(rng.integers(int(0.25 * h), int(0.6 * h)))
            top = int(rng.integers(0, h - rows))
            rgb[top:top + rows] = rng.integers(0, 256, rgb[top:top + rows].shape, dtype=np.uint8)
            depth[top:top + rows] = rng.integers(0, 65536, depth[top:top + rows].shape, dtype=np.uint16)
        return rgb, depth

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Stop feeding and drop the device; True when the threads have ended. Idempotent."""
        alive = self._halt(timeout_s)
        with self._lock:
            self._device, self._sensors = None, None
        if self._t0 is not None:
            self.events.append(("stop", self._clock()))
        return not alive

    def __enter__(self) -> "SimulatedD435":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def threads(self) -> list[threading.Thread]:
        return list(self._threads)

    def _plug(self) -> None:
        dev, sensors = self._make_device()
        with self._lock:
            self._device, self._sensors = dev, sensors
        self._stop = threading.Event()
        frames: queue.Queue = queue.Queue(maxsize=self._prerender)
        first = self.due_frame_number(self._clock())
        self._threads = [threading.Thread(target=self._render_loop, args=(first, frames, self._stop),
                                          name="sim-d435 render", daemon=True),
                         threading.Thread(target=self._feed_loop, args=(frames, sensors, self._stop),
                                          name="sim-d435 feed", daemon=True)]
        for t in self._threads:
            t.start()

    def _halt(self, timeout_s: float = 2.0) -> bool:
        """Stop the threads; True if one is still alive after `timeout_s`."""
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        return any(t.is_alive() for t in self._threads)

    # -- frames -----------------------------------------------------------------------------
    @property
    def period_s(self) -> float:
        return 1.0 / self.preset.fps

    def due_s(self, n: int) -> float:
        return self._t0 + (n - 1) * self.period_s

    def due_frame_number(self, now: float) -> int:
        return max(1, int(np.floor((now - self._t0) / self.period_s + 1e-9)) + 1)

    def drive_time_s(self, n: int) -> float:
        return self.start_s + (n - 1) * self.period_s

    def pose(self, n: int) -> CameraPose:
        p = camera_poses(self.trajectory, np.array([self.drive_time_s(n)]), self.camera)
        return CameraPose(float(p["cam_x_m"][0]), float(p["cam_y_m"][0]), float(p["cam_yaw_rad"][0]))

    def frame_seed(self, n: int) -> int:
        return (self.seed * 1_000_003 + n) & 0x7FFFFFFF

    def _render(self, renderer: Renderer, n: int) -> tuple[np.ndarray, np.ndarray, CameraPose]:
        pose = self.pose(n)
        frame = renderer.render(pose, frame_seed=self.frame_seed(n))
        rgb = np.ascontiguousarray(frame.bgr[..., ::-1])  # the renderer draws BGR; rgb8 is RGB
        return rgb, np.ascontiguousarray(frame.depth_mm), pose

    def expected(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(rgb, depth_mm) of frame n, rendered again (deterministic): what the camera sent."""
        if self._check_renderer is None:
            self._check_renderer = Renderer(self.scene, self.config)
        rgb, depth, _ = self._render(self._check_renderer, n)
        return rgb, depth

    def _render_loop(self, n: int, frames: queue.Queue, stop: threading.Event) -> None:
        try:
            if self.render_threads:
                import numba

                numba.set_num_threads(min(self.render_threads, numba.config.NUMBA_NUM_THREADS))  # this thread's
            while not stop.is_set():
                if self.drive_time_s(n) > self.trajectory.duration_s:
                    logger.info("simulated D435: end of the drive at frame %d", n)
                    return
                due_now = self.due_frame_number(self._clock())
                if n < due_now - 1:  # more than a period late before it was even drawn: drop, as a camera does
                    self.late_skipped += due_now - n
                    n = due_now
                t = time.perf_counter()
                rgb, depth, pose = self._render(self._renderer, n)
                self.render_ms.append((time.perf_counter() - t) * 1e3)
                if len(self.render_ms) > 2 * SENT_KEEP_FRAMES:
                    del self.render_ms[:SENT_KEEP_FRAMES]
                item = (n, rgb, depth, pose)
                while not stop.is_set():
                    try:
                        frames.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                n += 1
        except BaseException as exc:  # a renderer failure must show in tests, not vanish in a thread
            self.error = exc
            logger.exception("simulated D435 render thread failed")

    def _feed_loop(self, frames: queue.Queue, sensors, stop: threading.Event) -> None:
        import pyrealsense2 as rs

        depth_sensor, depth_profile, colour_sensor, colour_profile = sensors
        p = self.preset
        try:
            while not stop.is_set():
                try:
                    n, rgb, depth, pose = frames.get(timeout=0.1)
                except queue.Empty:
                    continue
                wait = self.due_s(n) - self._clock()
                if wait > 0 and stop.wait(wait):
                    return
                paused, fault = self._fault_for_next()
                if paused:  # attached but silent: the frame is due and never sent
                    self.paused_skipped += 1
                    continue
                if fault:
                    rgb, depth = self._damaged(n, fault, rgb, depth)
                    self.faults_sent[fault] += 1
                ts_ms = (n - 1) * 1000.0 / p.fps
                for sensor, profile, pixels, bpp in ((depth_sensor, depth_profile, depth, 2),
                                                     (colour_sensor, colour_profile, rgb, 3)):
                    f = rs.software_video_frame()
                    f.pixels = pixels  # the binding copies the buffer
                    f.stride = p.width_px * bpp
                    f.bpp = bpp
                    f.timestamp = ts_ms
                    f.domain = rs.timestamp_domain.hardware_clock
                    f.frame_number = n
                    f.profile = profile
                    if bpp == 2:
                        f.depth_units = DEPTH_UNITS_M
                    sensor.on_video_frame(f)
                if len(self.sent) >= SENT_KEEP_FRAMES:  # bounded: the device runs for a whole drive
                    del self.sent[next(iter(self.sent))]
                self.sent[n] = SentFrame(n, self.drive_time_s(n), ts_ms, self._clock(), pose,
                                         frame_crc(rgb), frame_crc(depth), fault)
        except BaseException as exc:
            self.error = exc
            logger.exception("simulated D435 feed thread failed")
