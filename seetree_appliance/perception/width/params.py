"""The trunk-width pipeline's settings: one frozen dataclass per operation, validated when built.

Defaults are the original system's (REFERENCE.md §2.2) except where a fix changed the meaning
of a value; those places say so, and docs/perception.md "Trunk-width pipeline" lists them.
A bad value raises a ConfigError naming the section (`perception.width.<operation>`) and key.
When the appliance config gets a `[perception.width]` section it builds these dataclasses
and passes its own file name as `source`.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields

from seetree_appliance.errors import ConfigError
from seetree_appliance.perception.width.geometry import Intrinsics

DEFAULT_SOURCE = "width pipeline settings"
CLASS_NAMES = ("trunk", "post")
# Overlap |A∩B|/(|A|+|B|) = o is the same test as IoU = o/(1-o); the original's 0.3 is IoU 3/7
ORIGINAL_OVERLAP_THRESHOLD = 0.3
ORIGINAL_MAX_IOU = ORIGINAL_OVERLAP_THRESHOLD / (1.0 - ORIGINAL_OVERLAP_THRESHOLD)


class _Checked:
    """Validation helpers shared by the per-operation dataclasses."""

    SECTION = "perception.width"
    source: str

    def _fail(self, key: str, problem: str) -> None:
        raise ConfigError(self.source, problem, section=self.SECTION, key=key)

    def _number(self, key: str, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> None:
        value = getattr(self, key)
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            self._fail(key, f"must be a finite number (got {value!r})")
        too_low = value <= lo if lo_open else value < lo
        too_high = value >= hi if hi_open else value > hi
        if too_low or too_high:
            lo_text = f"> {lo}" if lo_open else f">= {lo}"
            hi_text = f"< {hi}" if hi_open else f"<= {hi}"
            self._fail(key, f"must be {lo_text} and {hi_text} (got {value})")

    def _integer(self, key: str, lo: int) -> None:
        value = getattr(self, key)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            self._fail(key, f"must be a whole number (got {value!r})")
        if value < lo:
            self._fail(key, f"must be >= {lo} (got {value})")

    def _flag(self, key: str) -> None:
        if not isinstance(getattr(self, key), bool):
            self._fail(key, f"must be true or false (got {getattr(self, key)!r})")


@dataclass(frozen=True)
class SegmentationParams(_Checked):
    """1. Segmentation. The model's own score threshold lives in SegmenterConfig; this is the
    original's `seg_model_confidence_threshold`, applied to whatever detections come in."""

    SECTION = "perception.width.segmentation"
    min_score: float = 0.7  # detections scoring below this are dropped
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        self._number("min_score", 0.0, 1.0)


@dataclass(frozen=True)
class ClassFilterParams(_Checked):
    """2. Class filter: keep only these classes (the segmenter's class map already maps the
    model's ids to "trunk"/"post"; anything else, e.g. a sprinkler class, is dropped)."""

    SECTION = "perception.width.class_filter"
    keep_classes: tuple[str, ...] = CLASS_NAMES
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        classes = (self.keep_classes,) if isinstance(self.keep_classes, str) else tuple(self.keep_classes)
        object.__setattr__(self, "keep_classes", classes)
        if not classes:
            self._fail("keep_classes", f"needs at least one of {', '.join(CLASS_NAMES)}")
        for name in classes:
            if name not in CLASS_NAMES:
                self._fail("keep_classes", f"unknown class {name!r}; use {' and/or '.join(CLASS_NAMES)}")


@dataclass(frozen=True)
class LargestSegmentParams(_Checked):
    """3. Largest segment (required): each mask keeps its largest connected component."""

    SECTION = "perception.width.largest_segment"
    connectivity: int = 8  # 8 as the original (skimage connectivity=2); 4 splits diagonal touches
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        if self.connectivity not in (4, 8):
            self._fail("connectivity", f"must be 4 or 8 (got {self.connectivity!r})")


@dataclass(frozen=True)
class OverlapFilterParams(_Checked):
    """4. Overlap filter across all instances and classes (same object seen as trunk and post).

    Fix: the test is IoU, not the original's |A∩B|/(|A|+|B|) (which tops out at 0.5). The
    default IoU 3/7 makes exactly the original's decisions at its 0.3.
    """

    SECTION = "perception.width.overlap_filter"
    include: bool = True
    max_iou: float = ORIGINAL_MAX_IOU  # a mask overlapping a better-scoring one by more is dropped
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        self._flag("include")
        self._number("max_iou", 0.0, 1.0, lo_open=True, hi_open=True)


@dataclass(frozen=True)
class DepthParams(_Checked):
    """5. Depth percentile (required). Rows in the top and bottom bands are not used for depth
    (ground and canopy); zeros in the depth image are invalid and skipped."""

    SECTION = "perception.width.depth"
    top_ignore_fraction: float = 0.5  # of the image height
    bottom_ignore_fraction: float = 0.2
    min_points: int = 500  # valid depth pixels needed, else the instance is dropped
    percentile: float = 65.0  # depth = this percentile of the valid depths
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        self._number("top_ignore_fraction", 0.0, 1.0, hi_open=True)
        self._number("bottom_ignore_fraction", 0.0, 1.0, hi_open=True)
        if self.top_ignore_fraction + self.bottom_ignore_fraction >= 1.0:
            self._fail("bottom_ignore_fraction", "top_ignore_fraction + bottom_ignore_fraction must be < 1, "
                       f"or no rows are left for depth (got {self.top_ignore_fraction} + {self.bottom_ignore_fraction})")
        self._integer("min_points", 1)
        self._number("percentile", 0.0, 100.0)


@dataclass(frozen=True)
class DepthFilterParams(_Checked):
    """6. Depth filter: only the adjacent row (the next one is ~3.3 m away)."""

    SECTION = "perception.width.depth_filter"
    include: bool = True
    max_depth_m: float = 2.0  # kept iff depth < this
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        self._flag("include")
        self._number("max_depth_m", 0.0, 100.0, lo_open=True)


@dataclass(frozen=True)
class EdgeFilterParams(_Checked):
    """7. Edge filter: drop objects cut by the left/right image border."""

    SECTION = "perception.width.edge_filter"
    include: bool = True
    edge_fraction: float = 0.05  # each edge zone is this fraction of the image width
    max_fraction_in_edge: float = 0.1  # of the mask's pixels, both zones together
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        self._flag("include")
        self._number("edge_fraction", 0.0, 0.5, hi_open=True)
        self._number("max_fraction_in_edge", 0.0, 1.0)


@dataclass(frozen=True)
class PositionFilterParams(_Checked):
    """8. Position filter: the mask must reach within `bottom_fraction` of the image height
    from the bottom and start within `top_fraction` of it from the top."""

    SECTION = "perception.width.position_filter"
    include: bool = True
    bottom_fraction: float = 0.5
    top_fraction: float = 0.65
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        self._flag("include")
        self._number("bottom_fraction", 0.0, 1.0, lo_open=True)
        self._number("top_fraction", 0.0, 1.0, lo_open=True)


@dataclass(frozen=True)
class WidthParams(_Checked):
    """9. Width from the mask with lean correction (required)."""

    SECTION = "perception.width.width"
    segment_length_rows: int = 15  # rows in the window that measures the local lean
    percentile: float = 50.0  # of the lean-corrected row widths
    min_rows: int = 10  # measurable rows needed (fix: the original returned width 0 at <= 15)
    cylinder_axis_offset: bool = True  # range to the trunk axis = measured surface + offset (see ops_width)
    full_confidence_rows: int = 60  # measurable rows at which row coverage no longer lowers confidence
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        self._integer("segment_length_rows", 2)
        self._number("percentile", 0.0, 100.0)
        self._integer("min_rows", 2)
        self._flag("cylinder_axis_offset")
        self._integer("full_confidence_rows", 1)


@dataclass(frozen=True)
class WidthCorrectionParams(_Checked):
    """10. Width correction: width' = scale·width + slope·|u − cx| + intercept (additive, as the
    original's code; its yaml comment said multiplicative).

    The defaults change nothing. The original's 2024 values (slope −0.000028 m/px, intercept
    0.001 m) mostly undid the off-axis stretch of its uniform m/px scale, which the geometric
    width of step 9 no longer has, so they would correct twice; `original_2024()` and
    `original_2023()` give them for comparison runs. Re-fit on calibrated data.
    """

    SECTION = "perception.width.width_correction"
    include: bool = True
    scale: float = 1.0
    slope_m_per_px: float = 0.0  # per pixel of |u − cx|
    intercept_m: float = 0.0
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        self._flag("include")
        self._number("scale", 0.0, 10.0, lo_open=True)
        self._number("slope_m_per_px", -0.1, 0.1)
        self._number("intercept_m", -0.1, 0.1)

    @classmethod
    def original_2024(cls) -> WidthCorrectionParams:
        return cls(slope_m_per_px=-0.000028, intercept_m=0.001)

    @classmethod
    def original_2023(cls) -> WidthCorrectionParams:
        """calibrate_widths.py, fitted on the Sept-2023 Warthog data."""
        return cls(scale=1.05791, slope_m_per_px=-2.0884e-5, intercept_m=-0.006246)


@dataclass(frozen=True)
class WidthPipelineParams:
    """All ten operations' settings, plus the camera. `intrinsics=None` takes the D435 preset
    for the frame's size (geometry.D435_COLOUR_PRESETS)."""

    segmentation: SegmentationParams = field(default_factory=SegmentationParams)
    class_filter: ClassFilterParams = field(default_factory=ClassFilterParams)
    largest_segment: LargestSegmentParams = field(default_factory=LargestSegmentParams)
    overlap_filter: OverlapFilterParams = field(default_factory=OverlapFilterParams)
    depth: DepthParams = field(default_factory=DepthParams)
    depth_filter: DepthFilterParams = field(default_factory=DepthFilterParams)
    edge_filter: EdgeFilterParams = field(default_factory=EdgeFilterParams)
    position_filter: PositionFilterParams = field(default_factory=PositionFilterParams)
    width: WidthParams = field(default_factory=WidthParams)
    width_correction: WidthCorrectionParams = field(default_factory=WidthCorrectionParams)
    intrinsics: Intrinsics | None = None
    source: str = DEFAULT_SOURCE

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("intrinsics", "source"):
                continue
            expected = f.default_factory  # type: ignore[misc]
            if not isinstance(getattr(self, f.name), expected):  # type: ignore[arg-type]
                raise ConfigError(self.source, f"must be a {expected.__name__} (got {type(getattr(self, f.name)).__name__})",  # type: ignore[union-attr]
                                  section="perception.width", key=f.name)
        if self.intrinsics is not None and not isinstance(self.intrinsics, Intrinsics):
            raise ConfigError(self.source, f"must be an Intrinsics (got {type(self.intrinsics).__name__})",
                              section="perception.width", key="intrinsics")
