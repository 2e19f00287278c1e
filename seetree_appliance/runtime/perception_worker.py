"""The perception worker: camera frames -> trunk observations in the vehicle frame, in its own thread.

It takes the NEWEST frame from the camera thread's queue (older ones are dropped and
counted: the filter wants fresh detections, not a backlog), runs the ONNX segmenter and the
width pipeline, optionally visual odometry on the same frame, and hands a frozen
`TrunkObservations` to the owner loop's queue. `on_frame` sees every frame it processes (the
recorder records those, so that `seetree replay` has the frames the filter saw). The camera mount (lever arm and yaw from the
config) takes the pipeline's camera-frame positions into the vehicle frame.

A frame the camera cannot see through gives no observations at all, not an empty list: a
covered, dirty or dark lens (the colour image has almost no contrast) or no depth anywhere.
"No trunk seen" would be evidence (the filter's negative evidence: no trunk where the map
has one), and a blind camera has none to give; the filter loop then carries the estimate on
odometry (runtime/owner.py). Such frames, and frames the pipeline fails on for any reason,
are counted by reason in `stats()["rejected"]` and logged (each reason once, then a summary
at most every 10 s); no error in a frame stops the worker.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from seetree_appliance.errors import SeeTreeError
from seetree_appliance.odometry.visual_params import forward_axis_for_yaw
from seetree_appliance.perception.width.geometry import camera_to_vehicle
from seetree_appliance.runtime.events import TrunkObservations
from seetree_appliance.sensors.thread import SampleQueue

logger = logging.getLogger("seetree.perception")

# A blind frame (`blind_reason`). The simulator's scenes span about 145 levels between the 1st
# and 99th percentile of brightness and have depth on about half the pixels; a hand over the
# lens or the night leaves a few levels of sensor noise, mud or a cap a flat grey.
BLIND_CONTRAST_LEVELS = 12.0
BLIND_MIN_DEPTH_FRAC = 0.01
REJECT_LOG_EVERY_S = 10.0


class BlindFrame(SeeTreeError):
    """A frame the camera could not see through (no observations, not zero trunks)."""


def blind_reason(rgb: np.ndarray, depth_mm: np.ndarray) -> str | None:
    """Why a frame shows nothing usable (a covered, dirty or dark lens, or no depth), or None."""
    sub = rgb[::4, ::4]
    grey = sub.mean(axis=2) if sub.ndim == 3 else sub
    lo, hi = np.percentile(grey, (1.0, 99.0))
    if hi - lo < BLIND_CONTRAST_LEVELS:
        what = "dark" if hi < 40 else "flat"
        return (f"blind: the colour image is {what} (brightness {lo:.0f} to {hi:.0f} from the 1st to the 99th "
                f"percentile): the lens is covered or dirty, or it is dark")
    valid = float(np.count_nonzero(depth_mm[::4, ::4])) / max(1, depth_mm[::4, ::4].size)
    if valid < BLIND_MIN_DEPTH_FRAC:
        return f"blind: depth on {valid:.1%} of the image: the stereo lenses are covered, or nothing is in range"
    return None


@dataclass(frozen=True)
class CameraMount:
    x_m: float  # lens ahead of the vehicle origin
    y_m: float  # lens left of the vehicle origin (right is negative)
    yaw_rad: float  # optical axis from vehicle x, counter-clockwise (-pi/2 = facing right)

    def to_vehicle(self, x_right_m: np.ndarray, z_m: np.ndarray) -> np.ndarray:
        return camera_to_vehicle(x_right_m, z_m, self.x_m, self.y_m, self.yaw_rad)

    @property
    def forward_axis_in_camera(self) -> tuple[float, float, float]:
        """The vehicle's forward direction in camera axes (x right, y down, z optical), for VO."""
        return forward_axis_for_yaw(self.yaw_rad)


class PerceptionWorker:
    def __init__(self, frames: SampleQueue, out: SampleQueue, mount: CameraMount, segmenter: Any,
                 *, visual_odometry: str | None = None, clock: Callable[[], float] = time.monotonic,
                 on_frame: Callable[[Any], None] | None = None, width_settings: Any = None) -> None:
        self.frames = frames
        self.out = out
        self.mount = mount
        self.segmenter = segmenter
        self.visual_odometry = visual_odometry
        self._clock = clock
        self.on_frame = on_frame  # every frame it processes, before processing (the recorder)
        self.width_settings = width_settings  # config [width_pipeline] (None: the pipeline's defaults)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="perception", daemon=True)
        self._pipeline = None
        self._intrinsics_key = None
        self._vo = None
        self.latest: tuple[Any, Any] | None = None  # (RgbdFrame, width FrameResult) of the newest frame
        self.processed = 0
        self.skipped = 0  # frames dropped because a newer one was waiting
        self.errors = 0
        self.last_error = ""
        self.rejected: dict[str, int] = {}  # frames without observations, by reason ("blind", "error")
        self._rejected_logged = 0
        self._rejected_logged_s = -float("inf")
        self.ms: list[float] = []

    def start(self) -> "PerceptionWorker":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 1.0) -> bool:
        self._stop.set()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stats(self) -> dict:
        ms = self.ms[-200:]
        return {"processed": self.processed, "skipped": self.skipped, "errors": self.errors,
                "rejected": dict(self.rejected),
                "ms_median": round(float(np.median(ms)), 1) if ms else None, "last_error": self.last_error}

    def _run(self) -> None:
        while not self._stop.is_set():
            frame = self.frames.get(timeout_s=0.1)
            if frame is None:
                continue
            newer = self.frames.drain()  # keep only the newest frame
            if newer:
                self.skipped += len(newer)
                frame = newer[-1]
            if self.on_frame is not None:
                self.on_frame(frame)
            try:
                self.out.put(self.process(frame))
            except BlindFrame as exc:
                self._reject("blind", frame, str(exc))
            except SeeTreeError as exc:  # a bad frame: count it, say why, go on
                self.errors += 1
                self._reject("bad frame", frame, str(exc))
            except Exception as exc:  # a bug or a frame nobody foresaw: this frame only, never the worker
                self.errors += 1
                self._reject("error", frame, f"{type(exc).__name__}: {exc}", exc)

    def _reject(self, kind: str, frame: Any, why: str, exc: BaseException | None = None) -> None:
        """Count a frame without observations; log each reason once, then at most every 10 s."""
        first = kind not in self.rejected
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        self.last_error = f"frame {getattr(frame, 'frame_number', '?')}: {why}"
        total = sum(self.rejected.values())
        now = self._clock()
        if first or now - self._rejected_logged_s >= REJECT_LOG_EVERY_S:
            since = total - self._rejected_logged
            self._rejected_logged, self._rejected_logged_s = total, now
            logger.warning("perception: no observations from %s%s", self.last_error,
                           f" ({since} frames without observations since the last report)" if since > 1 else "",
                           exc_info=exc if exc is not None and first else None)

    def _pipeline_for(self, frame):
        from seetree_appliance.perception.width import WidthPipeline, WidthPipelineParams
        from seetree_appliance.perception.width.geometry import Intrinsics

        h, w = frame.depth_mm.shape
        key = (w, h, frame.fx_px, frame.fy_px, frame.cx_px, frame.cy_px, frame.depth_scale_m_per_unit)
        if key != self._intrinsics_key:  # the camera's own intrinsics (read from the device at open)
            intr = Intrinsics(w, h, frame.fx_px, frame.fy_px, frame.cx_px, frame.cy_px,
                              frame.depth_scale_m_per_unit, "camera device")
            if self.width_settings is not None:  # [width_pipeline], as the tuning page saved it
                from seetree_appliance.display.tuning import pipeline_params

                params = pipeline_params(self.width_settings, intr)
            else:
                params = WidthPipelineParams(intrinsics=intr)
            self._pipeline = WidthPipeline(params, segmenter=self.segmenter)
            if self.visual_odometry:
                from seetree_appliance.odometry.visual import VisualOdometry
                from seetree_appliance.odometry.visual_params import VisualOdometryParams

                self._vo = VisualOdometry(intr, VisualOdometryParams(
                    detector=self.visual_odometry, forward_axis_in_camera=self.mount.forward_axis_in_camera))
            self._intrinsics_key = key
        return self._pipeline

    def process(self, frame) -> TrunkObservations:
        """The frame's observations; BlindFrame when it shows nothing usable."""
        t0 = self._clock()
        blind = blind_reason(frame.rgb, frame.depth_mm)
        if blind is not None:
            raise BlindFrame(blind)
        pipeline = self._pipeline_for(frame)
        result = pipeline.run(frame.rgb, frame.depth_mm, source=f"camera frame {frame.frame_number}")
        self.latest = (frame, result)  # for the display's camera picture (read-only references)
        trunks = result.trunks
        xy = self.mount.to_vehicle([t.position_m[0] for t in trunks], [t.position_m[1] for t in trunks])
        vo = float("nan")
        if self._vo is not None:
            vo = self._vo.step(frame.rgb, frame.depth_mm).along_track_m
        ms = (self._clock() - t0) * 1e3
        self.processed += 1
        self.ms.append(ms)
        if len(self.ms) > 1000:
            del self.ms[:500]
        xy.flags.writeable = False
        widths = np.array([t.width_m for t in trunks], float)
        posts = np.array([t.class_code == 1 for t in trunks], bool)
        widths.flags.writeable = posts.flags.writeable = False
        return TrunkObservations(frame.receipt_s, frame.frame_number, xy, widths, posts, vo, ms)
