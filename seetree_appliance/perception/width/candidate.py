"""What flows between the operations: the frame, the instances still in play, and what each
operation reports. All frozen; an operation returns new candidates rather than editing them."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from seetree_appliance.perception.width.geometry import Intrinsics


@dataclass(frozen=True, eq=False)
class Frame:
    """One checked RGB-D frame: rgb (H, W, 3) uint8, depth (H, W) uint16 in camera units."""

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics

    @property
    def height_px(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width_px(self) -> int:
        return int(self.depth.shape[1])


@dataclass(frozen=True, eq=False)
class RowWidths:
    """Step 9's per-row measurement of one mask (rows that touch no side border)."""

    rows_px: np.ndarray  # (n,) image row index
    left_px: np.ndarray  # (n,) leftmost mask column
    right_px: np.ndarray  # (n,) rightmost mask column
    centre_px: np.ndarray  # (n,) continuous convention: (left + right + 1) / 2
    lean_factor: np.ndarray  # (n,) |sin| of the centre line's angle to the horizontal (1 = upright)
    widths_m: np.ndarray  # (n,) lean-corrected metric width of each row


@dataclass(frozen=True, eq=False)
class Candidate:
    """One instance on its way through the pipeline.

    `index` is the position of its detection in the input list (the original's results_kept).
    Fields after `bbox` are filled in by the operations that measure them.
    """

    index: int
    class_name: str
    class_id: int
    score: float
    mask: np.ndarray  # bool (H, W), read-only
    bbox: tuple[int, int, int, int]  # row0, row1, col0, col1 of the mask pixels, half-open
    area_px: int
    discarded_mask: np.ndarray | None = None  # step 3: the smaller components it dropped
    depth_m: float | None = None  # step 5: percentile of the valid depths (z, metres)
    depth_points: int = 0
    depth_percentile: float = 50.0
    rows: RowWidths | None = None  # step 9
    width_m: float | None = None  # step 9, then step 10
    x_px: float | None = None  # step 9: median row centre, continuous convention
    position_m: tuple[float, float] | None = None  # step 9: (x right, z forward) of the trunk axis
    confidence: float | None = None  # step 9
    width_before_correction_m: float | None = None  # step 10


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(row0, row1, col0, col1), half-open, of the True pixels; None for an empty mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def crop(image: np.ndarray, bbox: tuple[int, int, int, int]) -> np.ndarray:
    r0, r1, c0, c1 = bbox
    return image[r0:r1, c0:c1]


@dataclass(frozen=True)
class Removal:
    """One instance an operation dropped, and why (one sentence with the numbers)."""

    index: int
    class_name: str
    reason: str


@dataclass(frozen=True)
class OperationStats:
    """What one operation did on one frame.

    called: it ran (False when switched off, or when no instances were left before it).
    applied: it changed something (removed an instance, or for step 3 cut a mask).
    metrics: per-measurement values keyed by detection index, e.g. {"depth_points": {0: 812}}.
    """

    name: str
    included: bool
    called: bool
    applied: bool
    seconds: float
    instances_in: int
    instances_out: int
    removed: tuple[Removal, ...] = ()
    metrics: Mapping[str, Mapping[int, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class OpOutput:
    """An operation's result before the pipeline adds timing and counts."""

    candidates: tuple[Candidate, ...]
    removed: tuple[Removal, ...] = ()
    metrics: Mapping[str, Mapping[int, float]] = field(default_factory=dict)
    applied: bool | None = None  # None: applied iff something was removed
    inputs: tuple[Candidate, ...] | None = None  # step 1 only: every detection as a candidate


def split_kept(candidates: tuple[Candidate, ...], reasons: Mapping[int, str]) -> tuple[tuple[Candidate, ...], tuple[Removal, ...]]:
    """Candidates whose index has no reason, and a Removal for each that has one."""
    kept = tuple(c for c in candidates if c.index not in reasons)
    removed = tuple(Removal(c.index, c.class_name, reasons[c.index]) for c in candidates if c.index in reasons)
    return kept, removed
