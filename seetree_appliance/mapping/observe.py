"""Recorded RGB-D frames -> trunk detections in the camera frame, as the appliance measures them.

The same segmenter and width pipeline as the perception worker (runtime/perception_worker.py),
with the config's [width_pipeline] settings and the frame's own intrinsics, except the
segmentation score: [mapping] min_score, lower than the live default, so that the posts the
shipped model scores about 0.4 are kept (a false trunk seen once is dropped later, when the
detections of a trunk are counted). Frames can be shared out over worker processes; at most
a few are in flight at once, so a long recording is never held in memory.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np


@dataclass(frozen=True)
class FrameDetections:
    """One frame's kept trunks: camera frame (x right, z along the optical axis), level camera."""

    session: str
    receipt_s: float
    frame_number: int
    x_right_m: np.ndarray
    z_m: np.ndarray
    width_m: np.ndarray
    is_post: np.ndarray
    score: np.ndarray
    confidence: np.ndarray
    error: str = ""  # why perception failed on this frame (it then has no detections)

    def __len__(self) -> int:
        return int(self.width_m.size)


@dataclass(frozen=True)
class FrameInfo:
    """The image geometry of the frames (from the first frame; the camera does not change)."""

    width_px: int
    height_px: int
    fx_px: float
    cx_px: float


@dataclass(frozen=True)
class PerceptionSpec:
    """What a worker needs to build its own segmenter and pipeline (picklable)."""

    model_path: str
    providers: tuple[str, ...]
    min_score: float
    width_section: Any  # config.width_pipeline (WidthPipelineConfig)
    threads: int = 0


class FramePerceiver:
    def __init__(self, spec: PerceptionSpec) -> None:
        from seetree_appliance.perception import Segmenter, SegmenterConfig

        self.spec = spec
        self.segmenter = Segmenter(spec.model_path, SegmenterConfig(providers=spec.providers,
                                                                    intra_op_threads=spec.threads))
        self._key = None
        self._pipeline = None

    def _pipeline_for(self, frame):
        from seetree_appliance.display.tuning import pipeline_params
        from seetree_appliance.perception.width import WidthPipeline
        from seetree_appliance.perception.width.geometry import Intrinsics
        from seetree_appliance.perception.width.params import SegmentationParams

        h, w = frame.depth_mm.shape
        key = (w, h, frame.fx_px, frame.fy_px, frame.cx_px, frame.cy_px, frame.depth_scale_m_per_unit)
        if key != self._key:
            intr = Intrinsics(w, h, frame.fx_px, frame.fy_px, frame.cx_px, frame.cy_px,
                              frame.depth_scale_m_per_unit, "recorded frame")
            params = pipeline_params(self.spec.width_section, intr)
            params = replace(params, segmentation=SegmentationParams(min_score=self.spec.min_score,
                                                                     source="[mapping] min_score"))
            self._pipeline = WidthPipeline(params, segmenter=self.segmenter)
            self._key = key
        return self._pipeline

    def __call__(self, session: str, frame) -> FrameDetections:
        from seetree_appliance.errors import ConfigError, ModelError, SeeTreeError

        try:
            result = self._pipeline_for(frame).run(frame.rgb, frame.depth_mm,
                                                   source=f"recorded frame {frame.frame_number}")
        except (ConfigError, ModelError):
            raise  # the same for every frame: stop
        except SeeTreeError as exc:  # a bad frame (as the perception worker does): count it, go on
            return empty_detections(session, frame, str(exc))
        t = result.trunks
        arr = lambda values, dtype=float: np.array(list(values), dtype)  # noqa: E731
        return FrameDetections(session, float(frame.receipt_s), int(frame.frame_number),
                               arr(x.position_m[0] for x in t), arr(x.position_m[1] for x in t),
                               arr(x.width_m for x in t), arr((x.class_code == 1 for x in t), bool),
                               arr(x.score for x in t), arr(x.confidence for x in t))


def empty_detections(session: str, frame, error: str = "") -> FrameDetections:
    z = np.zeros(0)
    return FrameDetections(session, float(frame.receipt_s), int(frame.frame_number), z, z, z,
                           np.zeros(0, bool), z, z, error)


_WORKER: dict = {}


def _init_worker(spec: PerceptionSpec) -> None:
    _WORKER["perceiver"] = FramePerceiver(spec)


def _perceive(item: tuple[str, Any]) -> FrameDetections:
    return _WORKER["perceiver"](*item)


def perceive_frames(frames: Iterable[tuple[str, Any]], spec: PerceptionSpec, workers: int = 1,
                    on_done: Callable[[FrameDetections], None] | None = None) -> Iterator[FrameDetections]:
    """(session, RgbdFrame) pairs -> FrameDetections in the same order; `workers` processes."""
    workers = max(1, int(workers))
    if workers == 1:
        perceiver = FramePerceiver(spec)
        for session, frame in frames:
            out = perceiver(session, frame)
            if on_done:
                on_done(out)
            yield out
        return
    # Fork: the workers inherit the imported modules; each loads its own ONNX session, one thread.
    ctx = mp.get_context("fork")
    one_thread = replace(spec, threads=1)
    window = 2 * workers  # frames in flight: enough to keep the workers busy, few in memory
    with ctx.Pool(workers, initializer=_init_worker, initargs=(one_thread,)) as pool:
        pending: deque = deque()
        for item in frames:
            pending.append(pool.apply_async(_perceive, (item,)))
            if len(pending) >= window:
                out = pending.popleft().get()
                if on_done:
                    on_done(out)
                yield out
        while pending:
            out = pending.popleft().get()
            if on_done:
                on_done(out)
            yield out


def default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))
