"""RealSense D435 driver: colour (rgb8) + depth (z16) aligned to colour, as `RgbdFrame`s.

    source = RealSenseSource("848x480@15")                    # the first camera found
    source = RealSenseSource("640x480@30", serial="123456789", record_to="run.db3")
    source = RealSenseSource(playback="run.db3")              # or a .bag from older SDKs
    source = RealSenseSource(device_factory=sim.device)       # sim/realsense_device.SimulatedD435
    thread = SensorThread(source).start()

One code path drives all four: an `rs.pipeline` with an `rs.config` enabling the colour and
depth streams of the preset, `rs.align(rs.stream.color)`, and a wait bounded by the read
timeout: live streams are started into an `rs.frame_queue(8, keep_frames=True)` read with
`try_wait_for_frame`, playback with `pipeline.try_wait_for_frames` (both release the GIL, so
other threads run while they wait; see below for why two). Frame data is copied
into numpy arrays made read-only; the receipt stamp is the injected clock, `device_time_s` the
frame timestamp (ms -> s), `frame_number` the colour frame's number. Intrinsics (fx, fy, ppx,
ppy) are read from the colour stream profile the device reports and the depth scale from its
depth sensor (`get_depth_scale`, i.e. the `depth_units` option), at each open.

Presets (`PRESETS`): 848x480@15 (default), 848x480@30, 640x480@15, 640x480@30. Any other
`CameraPreset(width, height, fps)` the camera supports may be passed too.

What works in pyrealsense2 2.59.1 (tried in /tmp experiments, 2026-12-13):

- Software device -> pipeline: `pipeline.set_device(sw)` then `pipeline.start(config)` WORKS
  (streams resolve against the software sensors; the syncer pairs colour and depth frames
  that carry the same timestamp). `sw.add_to(ctx)` + `rs.pipeline(ctx)` does NOT: the context
  lists no device (`len(ctx.query_devices()) == 0`) and `start` raises "No device connected",
  with or without `config.enable_device(serial)`. So `device_factory` returns an `rs.device`
  and the driver hands it to `pipeline.set_device`.
- Recording: `config.enable_record_to_file` writes ROS2 SQLite recordings only: the path must
  end in `.db3` ("Output file must have .db3 extension" otherwise), and the file starts with
  "SQLite format 3". Recording works through `set_device` as well (a software device can be
  recorded). 2.59 cannot write `.bag` (ROS1).
- Playback: `config.enable_device_from_file(path, repeat_playback=False)`, then
  `playback.set_real_time(False)` so that no frame is dropped: every recorded frame comes out,
  bit-exact (images are stored as lossless PNG in sensor_msgs/CompressedImage). The reader
  also takes ROS1 `.bag` files (the format of SDKs before 2.56; a non-bag .bag fails in the
  ROS1 reader's "Error reading version line"); no real .bag is at hand here, so that path is
  not tested. At the end
  of a file (status `stopped`) `read` returns None for good and `stats()["playback_finished"]`
  turns True: a finished file is not a fault, so it never raises (no pointless reopening).
- Reading: the pipeline keeps only the newest frameset, so a reader that is late by one
  period loses one (the simulated drive lost 1 in ~300 at 15 fps while the renderer, which
  holds the GIL, shared two busy cores with it); started into a frame queue, the synced
  framesets wait there (none lost with the reader paused for 1 s). A playback started into a
  frame queue stalls after two framesets (status stays `playing`, with or without
  keep_frames), so playback is read from the pipeline, where non-real-time playback waits
  for the reader and loses nothing.
- Alignment: `rs.align` splats each depth pixel over the colour pixels its corners project to
  and keeps the nearest value, so even between identical intrinsics and identity extrinsics it
  is not the identity: ~4 % of the pixels of a rendered frame change (at depth edges), ~6 % of
  a random depth image. With `align="auto"` (default) the driver therefore skips `rs.align` when the
  depth stream is already registered to colour (same intrinsics, identity extrinsics depth ->
  colour), which is the case for the simulated D435 (the renderer draws colour-aligned depth)
  and never for a real D435 (its depth imager sits 15 mm from the colour one, other fx).
  `align="always"` runs `rs.align` in every case; `stats()["align"]` says which ("sdk" or
  "registered").

Faults: no camera at open -> `DeviceError` saying what to check (USB 3 port and cable, udev
rules 99-realsense-libusb.rules, `rs-enumerate-devices`). A camera that stops delivering
(unplugged, USB reset, the simulated device stopped) -> `DeviceError` after `stall_timeout_s`
without a frameset (or `first_frame_timeout_s` after open), or at once when
`device.is_connected()` turns False; `SensorThread` then closes, records the gap and reopens.
`pipeline.start` runs in a helper thread and is abandoned after `open_timeout_s`.
A frameset that arrives damaged is not delivered: `frame_problem` finds buffers cut short
(trailing rows of exact zeros under rows with data: a transfer that ended early) and bands of
noise (rows whose neighbouring pixels differ as random bytes do, far beyond any image or depth
edge). Each is counted by reason in `stats()["rejected"]` and logged (the first of a kind at
once, then a summary at most every 10 s); it still counts as a frame for the stall timeout
(the camera is there, it is the transfer that failed), so damaged frames never reopen the
camera. With
`record_to`, each reopen records to a new file (`run.db3`, `run-2.db3`, ...), so a replug does
not overwrite what was recorded before it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance.errors import DeviceError
from seetree_appliance.sensors.samples import RgbdFrame, frozen_array

logger = logging.getLogger("seetree.sensors.realsense")

MISSING_HINT = ("Check that the D435 is on a USB 3 port with a USB 3 cable (a USB 2 link cannot carry "
                "848x480 colour + depth), that the udev rules are installed "
                "(/etc/udev/rules.d/99-realsense-libusb.rules, then replug), and that "
                "`rs-enumerate-devices` lists the camera.")


@dataclass(frozen=True)
class CameraPreset:
    width_px: int
    height_px: int
    fps: int

    @property
    def name(self) -> str:
        return f"{self.width_px}x{self.height_px}@{self.fps}"

    @property
    def size_name(self) -> str:
        """The renderer's intrinsics preset name ('848x480')."""
        return f"{self.width_px}x{self.height_px}"


PRESETS: dict[str, CameraPreset] = {p.name: p for p in (CameraPreset(848, 480, 15), CameraPreset(848, 480, 30),
                                                        CameraPreset(640, 480, 15), CameraPreset(640, 480, 30))}
DEFAULT_PRESET = "848x480@15"
ALIGN_MODES = ("auto", "always")

# Damaged framesets (`frame_problem`). Rendered frames and real D435 frames stay far from these:
# neighbouring colour pixels differ by 8 levels at most in the simulator's scenes (a busy real
# scene by a few tens), random bytes by 85; neighbouring valid depth pixels by under 0.7 m on
# average along a row (edges are a few pixels of a row), random z16 by about 22 m.
TRUNCATED_MIN_ROWS_COLOUR = 8  # colour rows of exact zeros at the bottom (a sensor never gives 0, 0, 0)
TRUNCATED_MIN_FRAC_DEPTH = 0.125  # depth can lack data in places: only a long empty tail counts
NOISE_COLOUR_LEVELS = 48.0  # mean |difference| of neighbouring pixels along a row: noise above this
NOISE_DEPTH_M = 5.0  # the same for neighbouring valid depth pixels
NOISE_MIN_FRAC = 1 / 16  # of the rows (checked on every 4th)
PROBLEM_LOG_EVERY_S = 10.0


def frame_problem(rgb: np.ndarray, depth: np.ndarray, depth_scale_m_per_unit: float) -> str | None:
    """Why a frameset is damaged (a short transfer or a band of noise), or None.

    A dark, blank or empty picture is not damaged: that is for the perception worker to judge."""
    h = rgb.shape[0]
    if depth.shape[:2] != rgb.shape[:2]:
        return f"truncated: depth {depth.shape[1]}x{depth.shape[0]} and colour {rgb.shape[1]}x{h} differ"
    for name, img, min_rows in (("colour", rgb, TRUNCATED_MIN_ROWS_COLOUR),
                                ("depth", depth, max(1, int(TRUNCATED_MIN_FRAC_DEPTH * h)))):
        filled = img.reshape(h, -1).any(axis=1)
        if filled.any():
            tail = int(np.argmax(filled[::-1]))  # empty rows after the last row with data
            if tail >= min_rows:
                return f"truncated: the last {tail} of {h} rows of the {name} frame are empty"
    step = 4
    need = max(1, int(NOISE_MIN_FRAC * h / step))
    colour = rgb[::step].astype(np.int16)
    noisy = int(np.count_nonzero(np.abs(np.diff(colour, axis=1)).mean(axis=tuple(range(1, colour.ndim)))
                                 > NOISE_COLOUR_LEVELS))
    if noisy >= need:
        return f"garbled: {noisy * step} of {h} colour rows are noise"
    d = depth[::step].astype(np.int32)
    valid = (d[:, 1:] > 0) & (d[:, :-1] > 0)
    jumps = np.where(valid, np.abs(np.diff(d, axis=1)), 0).sum(axis=1) / np.maximum(valid.sum(axis=1), 1)
    noisy = int(np.count_nonzero(jumps * depth_scale_m_per_unit > NOISE_DEPTH_M))
    if noisy >= need:
        return f"garbled: {noisy * step} of {h} depth rows are noise"
    return None


def camera_preset(preset: str | CameraPreset) -> CameraPreset:
    """A preset by name ('848x480@15') or as given."""
    if isinstance(preset, CameraPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown camera preset {preset!r}; use one of {', '.join(PRESETS)} "
                         "or a CameraPreset(width, height, fps)") from None


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:  # pragma: no cover - it is a dependency; a broken install says so
        raise DeviceError("realsense", f"pyrealsense2 cannot be imported ({exc})",
                          hint="Install it: pip install pyrealsense2 (or the Jetson build of librealsense).") \
            from None
    return rs


def _intrinsics_equal(a, b) -> bool:
    return (a.width, a.height) == (b.width, b.height) and all(
        abs(x - y) < 1e-4 for x, y in ((a.fx, b.fx), (a.fy, b.fy), (a.ppx, b.ppx), (a.ppy, b.ppy)))


def _registered(depth_profile, colour_profile) -> bool:
    """Depth already in the colour camera's frame and pixel grid (nothing for rs.align to do)."""
    try:
        e = depth_profile.get_extrinsics_to(colour_profile)
    except RuntimeError:  # no extrinsics known between them: only rs.align can say
        return False
    identity = np.allclose(np.asarray(e.rotation, float), np.eye(3).ravel(), atol=1e-6) and \
        np.allclose(np.asarray(e.translation, float), 0.0, atol=1e-6)
    return identity and _intrinsics_equal(depth_profile.get_intrinsics(), colour_profile.get_intrinsics())


class RealSenseSource:
    """`SensorSource` for a RealSense D4xx (or a playback file, or a software device)."""

    def __init__(self, preset: str | CameraPreset = DEFAULT_PRESET, *, serial: str | None = None,
                 record_to: str | Path | None = None, playback: str | Path | None = None,
                 device_factory: Callable[[], Any] | None = None, align: str = "auto",
                 stall_timeout_s: float = 1.0, first_frame_timeout_s: float = 5.0,
                 open_timeout_s: float = 10.0, frame_queue_size: int = 8, name: str | None = None) -> None:
        self.preset = camera_preset(preset)
        if align not in ALIGN_MODES:
            raise ValueError(f"align must be one of {', '.join(ALIGN_MODES)} (got {align!r})")
        if record_to is not None and playback is not None:
            raise ValueError("record_to and playback cannot be combined (the SDK refuses it)")
        if record_to is not None and Path(record_to).suffix != ".db3":
            raise ValueError(f"record_to {record_to}: pyrealsense2 2.59 records ROS2 .db3 files only; "
                             "name it *.db3")
        if playback is not None and Path(playback).suffix not in (".db3", ".bag"):
            raise ValueError(f"playback {playback}: expected a RealSense recording (.db3 or .bag)")
        self.serial = serial or None
        self.record_to = Path(record_to) if record_to is not None else None
        self.playback = Path(playback) if playback is not None else None
        self.device_factory = device_factory
        self.align_mode = align
        self.stall_timeout_s = stall_timeout_s
        self.first_frame_timeout_s = first_frame_timeout_s
        self.open_timeout_s = open_timeout_s
        if frame_queue_size < 1:
            raise ValueError(f"frame_queue_size must be >= 1 (got {frame_queue_size})")
        self.frame_queue_size = frame_queue_size
        if name is None:
            if self.playback is not None:
                name = f"realsense playback {self.playback.name}"
            elif device_factory is not None:
                name = "realsense (injected device)"
            else:
                name = f"realsense {self.serial}" if self.serial else "realsense"
        self.name = name
        self._lock = threading.Lock()
        self._pipe = None
        self._queue = None
        self._device = None
        self._playback_dev = None
        self._align = None
        self._clock: Callable[[], float] = time.monotonic
        self._opened_s = 0.0
        self._last_frame_s: float | None = None
        self._last_frame_number: int | None = None
        # what the device reported at the last open
        self.intrinsics: dict[str, float] | None = None
        self.depth_scale_m_per_unit: float | None = None
        self.device_info: dict[str, str] = {}
        self.recordings: list[Path] = []
        # counters
        self._frames = 0
        self._incomplete = 0
        self._skipped = 0
        self._stalls = 0
        self._opens = 0
        self._align_used = ""
        self._playback_finished = False
        self._rejected: dict[str, int] = {}  # damaged framesets by reason ("truncated", "garbled")
        self._rejected_logged = 0
        self._rejected_logged_s = -math.inf
        self.last_rejected = ""

    # -- SensorSource -----------------------------------------------------------------------
    def open(self, clock: Callable[[], float]) -> None:
        rs = _rs()
        self.close()
        self._clock = clock
        if self.playback is not None and not self.playback.is_file():
            raise DeviceError(self.name, f"no recording at {self.playback}", hint="Check the path.")
        cfg = rs.config()
        pipe = rs.pipeline()
        device = None
        if self.playback is not None:
            cfg.enable_device_from_file(str(self.playback), repeat_playback=False)
        else:
            p = self.preset
            cfg.enable_stream(rs.stream.color, p.width_px, p.height_px, rs.format.rgb8, p.fps)
            cfg.enable_stream(rs.stream.depth, p.width_px, p.height_px, rs.format.z16, p.fps)
            if self.device_factory is not None:
                device = self.device_factory()
                if device is None:
                    raise DeviceError(self.name, "no camera (the device factory found none)", hint=MISSING_HINT)
                pipe.set_device(device)
            else:
                found = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
                if not found:
                    raise DeviceError(self.name, "no RealSense camera found", hint=MISSING_HINT)
                if self.serial is not None:
                    if self.serial not in found:
                        raise DeviceError(self.name, f"no camera with serial {self.serial} (found {', '.join(found)})",
                                          hint="Check [camera] serial, or leave it empty for the first camera.")
                    cfg.enable_device(self.serial)
            if self.record_to is not None:
                path = self._next_recording_path()
                cfg.enable_record_to_file(str(path))
                self.recordings.append(path)
        # Live streams go through a frame queue (framesets kept, oldest dropped when full): the
        # pipeline itself keeps only the latest frameset, so a reader that misses one period
        # (GIL, a busy core) would lose frames. A playback through a queue stalls after two
        # framesets in 2.59, so playback is read from the pipeline (non-real-time: no loss).
        queue = rs.frame_queue(self.frame_queue_size, keep_frames=True) if self.playback is None else None
        profile = self._start(pipe, cfg, queue)
        try:
            self._configure(rs, pipe, profile)
        except RuntimeError as exc:  # the SDK's errors while reading what the device reports
            self._stop_pipe(pipe)
            raise DeviceError(self.name, f"cannot read the stream settings ({exc})", hint=MISSING_HINT) from None
        except BaseException:
            self._stop_pipe(pipe)
            raise
        self._pipe = pipe
        self._queue = queue
        # for the is_connected() check; a playback file has no connection to lose
        self._device = None if self.playback is not None else (device if device is not None else profile.get_device())
        self._opened_s = clock()
        self._last_frame_s = None
        self._opens += 1

    def read(self, timeout_s: float) -> RgbdFrame | None:
        pipe = self._pipe
        if pipe is None:
            raise DeviceError(self.name, "not open")
        if self._playback_finished:
            return None
        timeout_ms = max(1, round(timeout_s * 1000))
        try:
            if self._queue is not None:
                ok, frame = self._queue.try_wait_for_frame(timeout_ms)
                if ok and not frame.is_frameset():  # a lone frame the syncer could not pair
                    with self._lock:
                        self._incomplete += 1
                    return None
                frames = frame.as_frameset() if ok else None
            else:
                ok, frames = pipe.try_wait_for_frames(timeout_ms)
        except RuntimeError as exc:  # the SDK lost the device under us
            raise DeviceError(self.name, f"streaming failed ({exc})", hint=MISSING_HINT) from None
        if not ok:
            self._check_alive()
            return None
        receipt = self._clock()
        if self._align is not None:
            frames = self._align.process(frames)
        colour, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not colour or not depth:
            with self._lock:
                self._incomplete += 1
            return None
        rgb = frozen_array(np.array(colour.get_data(), dtype=np.uint8, copy=True))
        depth_mm = frozen_array(np.array(depth.get_data(), dtype=np.uint16, copy=True))
        number = int(colour.get_frame_number())
        intr = self.intrinsics
        problem = frame_problem(rgb, depth_mm, self.depth_scale_m_per_unit)
        with self._lock:
            self._frames += 1
            if self._last_frame_number is not None and number > self._last_frame_number + 1:
                self._skipped += number - self._last_frame_number - 1
            self._last_frame_number = number
            self._last_frame_s = receipt  # damaged or not, the camera delivers: no stall
        if problem is not None:
            self._reject(number, problem)
            return None
        return RgbdFrame(receipt_s=receipt, device_time_s=float(colour.get_timestamp()) / 1000.0,
                         frame_number=number, rgb=rgb, depth_mm=depth_mm,
                         depth_scale_m_per_unit=self.depth_scale_m_per_unit,
                         fx_px=intr["fx_px"], fy_px=intr["fy_px"], cx_px=intr["cx_px"], cy_px=intr["cy_px"])

    def _reject(self, number: int, problem: str) -> None:
        """Count a damaged frameset; log the first of each kind at once, then at most every 10 s."""
        kind = problem.split(":", 1)[0]
        now = self._clock()
        with self._lock:
            first = kind not in self._rejected
            self._rejected[kind] = self._rejected.get(kind, 0) + 1
            self.last_rejected = f"frame {number}: {problem}"
            total = sum(self._rejected.values())
            due = first or now - self._rejected_logged_s >= PROBLEM_LOG_EVERY_S
            if due:
                since, self._rejected_logged, self._rejected_logged_s = total - self._rejected_logged, total, now
        if due:
            logger.warning("%s: damaged frame not delivered (%s)%s", self.name, self.last_rejected,
                           f"; {since} damaged since the last report" if since > 1 else "")

    def close(self) -> None:
        pipe, self._pipe = self._pipe, None
        self._queue = None
        self._device = None
        self._playback_dev = None
        self._align = None
        if pipe is not None:
            self._stop_pipe(pipe)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"preset": self.preset.name if self.playback is None else "playback",
                    "frames": self._frames, "incomplete": self._incomplete,
                    "rejected": dict(self._rejected), "last_rejected": self.last_rejected,
                    "skipped_frame_numbers": self._skipped, "stalls": self._stalls, "opens": self._opens,
                    "align": self._align_used, "intrinsics": dict(self.intrinsics or {}),
                    "depth_scale_m_per_unit": self.depth_scale_m_per_unit,
                    "device_info": dict(self.device_info),
                    "recordings": [str(p) for p in self.recordings],
                    "playback": None if self.playback is None else str(self.playback),
                    "playback_finished": self._playback_finished}

    # -- helpers ----------------------------------------------------------------------------
    def _next_recording_path(self) -> Path:
        base = self.record_to
        n = len(self.recordings)
        return base if n == 0 else base.with_name(f"{base.stem}-{n + 1}{base.suffix}")

    def _start(self, pipe, cfg, queue):
        """`pipe.start(cfg[, queue])` within `open_timeout_s` (a wedged USB device can block it for long)."""
        done = threading.Event()
        abandoned = threading.Event()
        result: dict[str, Any] = {}

        def run() -> None:
            try:
                result["profile"] = pipe.start(cfg) if queue is None else pipe.start(cfg, queue)
            except Exception as exc:  # noqa: BLE001 - any SDK failure becomes a DeviceError below
                result["error"] = exc
            done.set()
            if abandoned.is_set() and "profile" in result:
                self._stop_pipe(pipe)

        threading.Thread(target=run, name=f"{self.name} start", daemon=True).start()
        if not done.wait(self.open_timeout_s):
            abandoned.set()
            if done.is_set() and "profile" in result:  # finished just now
                return result["profile"]
            raise DeviceError(self.name, f"the pipeline did not start within {self.open_timeout_s:.0f} s",
                              hint=MISSING_HINT)
        if "error" in result:
            exc = result["error"]
            hint = "Check that the file is a RealSense recording." if self.playback is not None else MISSING_HINT
            raise DeviceError(self.name, f"cannot start streaming ({exc})", hint=hint)
        return result["profile"]

    @staticmethod
    def _stop_pipe(pipe) -> None:
        try:
            pipe.stop()
        except RuntimeError as exc:  # stopping a vanished device raises; it is stopped either way
            logger.debug("pipeline stop: %s", exc)

    def _configure(self, rs, pipe, profile) -> None:
        device = profile.get_device()
        try:
            colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
            depth = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        except RuntimeError as exc:
            raise DeviceError(self.name, f"no colour and depth streams ({exc})",
                              hint="A recording must hold both the colour and the depth stream.") from None
        ci = colour.get_intrinsics()
        self.intrinsics = {"width_px": ci.width, "height_px": ci.height, "fx_px": float(ci.fx),
                           "fy_px": float(ci.fy), "cx_px": float(ci.ppx), "cy_px": float(ci.ppy)}
        self.depth_scale_m_per_unit = self._depth_scale(rs, device)
        info = {}
        for key, field in (("name", rs.camera_info.name), ("serial", rs.camera_info.serial_number),
                           ("firmware", rs.camera_info.firmware_version), ("usb", rs.camera_info.usb_type_descriptor)):
            if device.supports(field):
                info[key] = device.get_info(field)
        self.device_info = info
        if self.align_mode == "auto" and _registered(depth, colour):
            self._align, self._align_used = None, "registered"
        else:
            self._align, self._align_used = rs.align(rs.stream.color), "sdk"
        if self.playback is not None:
            self._playback_dev = device.as_playback()
            self._playback_dev.set_real_time(False)
        self._last_frame_number = None
        self._playback_finished = False

    @staticmethod
    def _depth_scale(rs, device) -> float:
        """Metres per z16 unit. A recorder wrapping a software device does not type its
        sensors (`first_depth_sensor` raises), so look for the `depth_units` option too."""
        try:
            return float(device.first_depth_sensor().get_depth_scale())
        except RuntimeError:
            pass
        for sensor in device.query_sensors():
            if sensor.supports(rs.option.depth_units):
                return float(sensor.get_option(rs.option.depth_units))
        raise DeviceError("realsense", "the depth sensor reports no depth units",
                          hint="Update the camera firmware (rs-fw-update) or the SDK.")

    def _check_alive(self) -> None:
        """After a read timeout: a finished playback is quiet; a silent camera is gone."""
        rs = _rs()
        if self._playback_dev is not None:
            if self._playback_dev.current_status() == rs.playback_status.stopped:
                self._playback_finished = True
                logger.info("%s: end of recording", self.name)
            return
        now = self._clock()
        since, limit = (self._last_frame_s, self.stall_timeout_s) if self._last_frame_s is not None else \
            (self._opened_s, self.first_frame_timeout_s)
        gone = ""
        device = self._device
        if device is not None:
            try:
                if not device.is_connected():
                    gone = "the camera was disconnected"
            except RuntimeError:
                gone = "the camera was disconnected"
        if not gone and now - since > limit:
            gone = f"no frames for {now - since:.1f} s"
        if gone:
            with self._lock:
                self._stalls += 1
            raise DeviceError(self.name, gone, hint="Check the USB cable and port; the driver reopens it.")
