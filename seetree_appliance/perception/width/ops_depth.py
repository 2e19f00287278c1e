"""Steps 5-6: the depth of each instance, and the cut-off that keeps only the adjacent row."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from seetree_appliance.perception.width.candidate import Candidate, Frame, OpOutput, split_kept
from seetree_appliance.perception.width.params import DepthFilterParams, DepthParams


def depth_band_rows(height_px: int, params: DepthParams) -> tuple[int, int]:
    """Rows [start, stop) used for depth; the original's int() truncation of the bands."""
    return int(params.top_ignore_fraction * height_px), height_px - int(params.bottom_ignore_fraction * height_px)


def depth_percentile(frame: Frame, candidates: tuple[Candidate, ...], params: DepthParams) -> OpOutput:
    """Step 5: depth = `percentile` of the valid (non-zero) depths under the mask, between the
    ignore bands. An instance with no mask pixels there, or fewer than `min_points` valid
    depths, is dropped: its depth (and so its width) would rest on too little."""
    start, stop = depth_band_rows(frame.height_px, params)
    scale = frame.intrinsics.depth_scale_m_per_unit
    out: list[Candidate] = []
    reasons: dict[int, str] = {}
    points: dict[int, float] = {}
    depths: dict[int, float] = {}
    for c in candidates:
        r0, r1 = max(c.bbox[0], start), min(c.bbox[1], stop)
        if r0 >= r1:
            points[c.index] = 0.0
            reasons[c.index] = f"no mask pixels between the depth ignore bands (rows {start} to {stop - 1})"
            continue
        cols = slice(c.bbox[2], c.bbox[3])
        under = frame.depth[r0:r1, cols][c.mask[r0:r1, cols]]
        if under.size == 0:
            points[c.index] = 0.0
            reasons[c.index] = f"no mask pixels between the depth ignore bands (rows {start} to {stop - 1})"
            continue
        valid = under[under > 0]
        points[c.index] = float(valid.size)
        if valid.size < params.min_points:
            reasons[c.index] = (f"only {valid.size} valid depth points under the mask between the ignore bands "
                                f"< min_points {params.min_points}")
            continue
        depth_m = float(np.percentile(valid, params.percentile)) * scale
        depths[c.index] = depth_m
        out.append(replace(c, depth_m=depth_m, depth_points=int(valid.size), depth_percentile=params.percentile))
    _, removed = split_kept(candidates, reasons)
    return OpOutput(tuple(out), removed, {"depth_points": points, "depth_m": depths})


def depth_filter(frame: Frame, candidates: tuple[Candidate, ...], params: DepthFilterParams) -> OpOutput:
    """Step 6: keep depth < max_depth_m (the next row, ~3.3 m away, is not used)."""
    reasons = {c.index: f"depth {c.depth_m:.2f} m >= max_depth_m {params.max_depth_m:.2f} m"
               for c in candidates if c.depth_m is None or c.depth_m >= params.max_depth_m}
    kept, removed = split_kept(candidates, reasons)
    return OpOutput(kept, removed, {"depth_m": {c.index: float(c.depth_m or 0.0) for c in candidates}})
