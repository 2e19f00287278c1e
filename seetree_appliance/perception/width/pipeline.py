"""The ten operations in order, with timing and per-operation statistics for every frame.

    result = run_frame(rgb, depth, detections, WidthPipelineParams())
    for t in result.trunks: t.class_name, t.x_px, t.position_m, t.depth_m, t.width_m, t.confidence
    result.stats("depth_filter").removed; result.timings_s

No threads, no I/O; the segmenter (when given) is called from `run` and timed as step 1.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from seetree_appliance.errors import FrameError
from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.width import ops_depth, ops_filters, ops_masks, ops_width
from seetree_appliance.perception.width.candidate import Candidate, Frame, OperationStats, OpOutput
from seetree_appliance.perception.width.geometry import Intrinsics, preset_for
from seetree_appliance.perception.width.params import WidthPipelineParams

# (name, function, params attribute, has an include switch), in the original's order
Operation = Callable[[Frame, tuple[Candidate, ...], Any], OpOutput]
OPERATIONS: tuple[tuple[str, Operation, str, bool], ...] = (
    ("class_filter", ops_masks.class_filter, "class_filter", False),
    ("largest_segment", ops_masks.largest_segment, "largest_segment", False),
    ("overlap_filter", ops_masks.overlap_filter, "overlap_filter", True),
    ("depth_percentile", ops_depth.depth_percentile, "depth", False),
    ("depth_filter", ops_depth.depth_filter, "depth_filter", True),
    ("edge_filter", ops_filters.edge_filter, "edge_filter", True),
    ("position_filter", ops_filters.position_filter, "position_filter", True),
    ("width", ops_width.width, "width", False),
    ("width_correction", ops_width.width_correction, "width_correction", True),
)
OPERATION_NAMES = ("segmentation",) + tuple(op[0] for op in OPERATIONS)


@dataclass(frozen=True)
class TrunkMeasurement:
    """One trunk or post the pipeline kept."""

    detection_index: int  # position in the detection list (for drawing)
    class_name: str  # "trunk" or "post"
    class_id: int  # the model's class id
    score: float  # the detection's score
    x_px: float  # image column of the trunk's centre line (continuous: column u covers [u, u+1))
    position_m: tuple[float, float]  # trunk axis in the camera frame: (x right, z forward)
    depth_m: float  # depth percentile of the visible surface (z along the optical axis)
    width_m: float  # diameter, after the width correction
    confidence: float  # 0..1: score x row coverage x row consistency

    @property
    def class_code(self) -> int:
        """The map's and the localizer's convention: 0 trunk (tree), 1 post."""
        return 0 if self.class_name == "trunk" else 1


@dataclass(frozen=True, eq=False)
class OperationStep:
    """One operation's input and output instances, kept for the visualisations."""

    name: str
    params: Any
    before: tuple[Candidate, ...]
    after: tuple[Candidate, ...]
    stats: OperationStats


@dataclass(frozen=True, eq=False)
class FrameResult:
    trunks: tuple[TrunkMeasurement, ...]
    steps: tuple[OperationStep, ...]  # all ten, in order, also those not called
    intrinsics: Intrinsics
    total_seconds: float

    @property
    def operations(self) -> tuple[OperationStats, ...]:
        return tuple(s.stats for s in self.steps)

    def step(self, name: str) -> OperationStep:
        for s in self.steps:
            if s.name == name:
                return s
        raise KeyError(f"no operation {name!r}; the operations are {', '.join(OPERATION_NAMES)}")

    def stats(self, name: str) -> OperationStats:
        return self.step(name).stats

    @property
    def timings_s(self) -> dict[str, float]:
        return {s.name: s.stats.seconds for s in self.steps}

    def summary(self) -> dict[str, Any]:
        """Plain values for a display or a log line (no arrays, no algorithm objects)."""
        return {
            "trunks": [{"class": t.class_name, "x_px": round(t.x_px, 1), "x_m": round(t.position_m[0], 3),
                        "z_m": round(t.position_m[1], 3), "width_mm": round(1000 * t.width_m, 1),
                        "confidence": round(t.confidence, 2)} for t in self.trunks],
            "removed": {s.name: len(s.stats.removed) for s in self.steps if s.stats.removed},
            "ms": {s.name: round(1000 * s.stats.seconds, 2) for s in self.steps if s.stats.called},
            "total_ms": round(1000 * self.total_seconds, 2),
        }


def check_frame(rgb: object, depth: object, intrinsics: Intrinsics | None, source: str = "camera frame") -> Frame:
    """The frame if the pipeline can use it; a FrameError saying what is wrong otherwise."""
    for name, image in (("colour image", rgb), ("depth image", depth)):
        if not isinstance(image, np.ndarray):
            raise FrameError(f"{source}: the {name} is a {type(image).__name__}, not a numpy array. Pass the "
                             "RealSense frames as numpy arrays (np.asanyarray(frame.get_data())).")
        if image.size == 0:
            raise FrameError(f"{source}: the {name} is empty (shape {image.shape}); the frame was probably "
                             "truncated in transfer. Skip it and take the next frame.")
    assert isinstance(rgb, np.ndarray) and isinstance(depth, np.ndarray)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise FrameError(f"{source}: the colour image is {rgb.dtype} {rgb.shape}, not uint8 (height, width, 3). "
                         "Use the RealSense rgb8 colour stream.")
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise FrameError(f"{source}: the depth image is {depth.dtype} {depth.shape}, not uint16 (height, width). "
                         "Use the RealSense z16 depth stream aligned to colour (rs.align(rs.stream.color)).")
    if depth.shape != rgb.shape[:2]:
        raise FrameError(f"{source}: the depth image is {depth.shape[0]}x{depth.shape[1]} (rows x columns) but the "
                         f"colour image is {rgb.shape[0]}x{rgb.shape[1]}. A truncated frame, or depth not aligned to "
                         "colour: align depth to colour and skip frames whose sizes differ.")
    h, w = depth.shape
    if intrinsics is None:
        intrinsics = preset_for(w, h)
        if intrinsics is None:
            raise FrameError(f"{source}: the frame is {w}x{h} px and there is no D435 preset for that size "
                             "(848x480, 640x480). Pass this stream's intrinsics in WidthPipelineParams.intrinsics.")
    elif (intrinsics.width_px, intrinsics.height_px) != (w, h):
        raise FrameError(f"{source}: the frame is {w}x{h} px but the intrinsics ({intrinsics.source}) are for "
                         f"{intrinsics.width_px}x{intrinsics.height_px}. Give the intrinsics of this stream, or "
                         "Intrinsics.scaled() for a resized one.")
    return Frame(rgb, depth, intrinsics)


def _stats(name: str, included: bool, called: bool, seconds: float, n_in: int, out: OpOutput | None) -> OperationStats:
    if out is None:
        return OperationStats(name, included, called, False, seconds, n_in, n_in)
    applied = bool(out.removed) if out.applied is None else out.applied
    metrics = MappingProxyType({k: MappingProxyType(dict(v)) for k, v in out.metrics.items()})  # read-only
    return OperationStats(name, included, called, applied, seconds, n_in, len(out.candidates), out.removed, metrics)


def _measurement(c: Candidate) -> TrunkMeasurement:
    assert c.width_m is not None and c.x_px is not None and c.position_m is not None
    assert c.depth_m is not None and c.confidence is not None
    return TrunkMeasurement(c.index, c.class_name, c.class_id, c.score, c.x_px, c.position_m, c.depth_m,
                            c.width_m, c.confidence)


class WidthPipeline:
    """The trunk-width pipeline over one frame at a time. With a `segmenter` (anything with
    `segment(rgb) -> list[Detection]`), `run` segments the frame itself."""

    def __init__(self, params: WidthPipelineParams | None = None, segmenter: Any = None) -> None:
        self.params = params if params is not None else WidthPipelineParams()
        self.segmenter = segmenter

    def run(self, rgb: np.ndarray, depth: np.ndarray, detections: Sequence[Detection] | None = None,
            source: str = "camera frame") -> FrameResult:
        t_start = time.perf_counter()
        frame = check_frame(rgb, depth, self.params.intrinsics, source)
        if detections is None and self.segmenter is None:
            raise ValueError("WidthPipeline.run needs detections, or a segmenter given to WidthPipeline()")
        t0 = time.perf_counter()
        if detections is None:
            detections = self.segmenter.segment(rgb)
        seg = ops_masks.segmentation(frame, detections, self.params.segmentation)
        steps = [OperationStep("segmentation", self.params.segmentation, seg.inputs or (), seg.candidates,
                               _stats("segmentation", True, True, time.perf_counter() - t0, len(detections), seg))]
        candidates = seg.candidates
        for name, operation, attribute, switchable in OPERATIONS:
            op_params = getattr(self.params, attribute)
            included = not switchable or op_params.include
            if not included or not candidates:  # the original skips every operation once nothing is left
                steps.append(OperationStep(name, op_params, candidates, candidates,
                                           _stats(name, included, False, 0.0, len(candidates), None)))
                continue
            t0 = time.perf_counter()
            out = operation(frame, candidates, op_params)
            seconds = time.perf_counter() - t0
            steps.append(OperationStep(name, op_params, candidates, out.candidates,
                                       _stats(name, True, True, seconds, len(candidates), out)))
            candidates = out.candidates
        trunks = tuple(_measurement(c) for c in candidates)
        return FrameResult(trunks, tuple(steps), frame.intrinsics, time.perf_counter() - t_start)


def run_frame(rgb: np.ndarray, depth: np.ndarray, detections: Sequence[Detection],
              params: WidthPipelineParams | None = None) -> FrameResult:
    """One frame through the pipeline: see WidthPipeline.run."""
    return WidthPipeline(params).run(rgb, depth, detections)
