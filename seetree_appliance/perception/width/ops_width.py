"""Steps 9-10: the width from the mask's rows with lean correction, then the empirical correction.

Per row the mask's leftmost and rightmost pixels give a horizontal chord. A leaning trunk's
chord is longer than its cross-section by 1/|sin| of the centre line's angle to the horizontal;
that angle comes from a least-squares line through the row centres in a window of
`segment_length_rows` rows around each row. Each chord's two edge rays are tangents to the
trunk, which gives its diameter from the range (geometry.cylinder_diameter_m); the width is a
percentile of the rows' diameters.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from seetree_appliance.perception.width.candidate import Candidate, Frame, OpOutput, RowWidths, crop, split_kept
from seetree_appliance.perception.width.geometry import (Intrinsics, axis_offset_radii_for_percentile, camera_point_m,
                                                         cylinder_diameter_m, optical_u, ray_angle_rad)
from seetree_appliance.perception.width.params import WidthCorrectionParams, WidthParams


def row_extents(c: Candidate, width_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(rows, left, right) of the mask's rows that can be measured, and how many rows touched a
    side border. Empty rows are found as empty (fix: the original took leftmost column 0 as
    "empty", which also threw away real rows starting at column 0)."""
    r0, r1, c0, c1 = c.bbox
    m = crop(c.mask, c.bbox)
    has = m.any(axis=1)
    left = m.argmax(axis=1) + c0
    right = c1 - 1 - m[:, ::-1].argmax(axis=1)
    at_border = has & ((left == 0) | (right == width_px - 1))  # cut by the border: true width unknown
    keep = has & ~at_border
    rows = np.arange(r0, r1)
    return rows[keep], left[keep], right[keep], int(np.count_nonzero(at_border))


def local_slope(y: np.ndarray, x: np.ndarray, window: int) -> np.ndarray:
    """dx/dy of a least-squares line through `window` consecutive points around each point
    (the window slides inwards at the ends, so every row gets a full window; fix: the
    original left the last block's rows at width 0). Vectorised with cumulative sums."""
    n = y.size
    length = min(window, n)
    start = np.clip(np.arange(n) - length // 2, 0, n - length)
    stop = start + length
    y0 = y - y.mean()  # centring keeps the sums small, so the differences stay exact
    x0 = x - x.mean()

    def window_sum(v: np.ndarray) -> np.ndarray:
        cs = np.concatenate(([0.0], np.cumsum(v)))
        return cs[stop] - cs[start]

    sy, sx, syy, syx = window_sum(y0), window_sum(x0), window_sum(y0 * y0), window_sum(y0 * x0)
    return (length * syx - sy * sx) / (length * syy - sy * sy)  # > 0: rows are distinct


def measure_rows(c: Candidate, intr: Intrinsics, rows: np.ndarray, left: np.ndarray, right: np.ndarray,
                 params: WidthParams) -> RowWidths:
    """Lean-corrected metric width of each measurable row."""
    centre = (left + right + 1) / 2.0  # continuous convention; fix: the original truncated to int
    slope_px = local_slope(rows.astype(np.float64), centre, params.segment_length_rows)
    slope_metric = slope_px * intr.fy_px / intr.fx_px  # the lean in the scene, not in pixels
    lean_factor = 1.0 / np.sqrt(1.0 + slope_metric * slope_metric)
    theta_left = ray_angle_rad(optical_u(left.astype(np.float64)), intr)  # the left pixel's left edge
    theta_right = ray_angle_rad(optical_u(right + 1.0), intr)  # the right pixel's right edge
    half_angle = 0.5 * (theta_right - theta_left) * lean_factor
    surface_range_m = float(c.depth_m) / np.cos(0.5 * (theta_left + theta_right))  # depth is z, not range
    widths = cylinder_diameter_m(half_angle, surface_range_m, _axis_offset(c, params))
    return RowWidths(rows, left, right, centre, lean_factor, widths)


def _axis_offset(c: Candidate, params: WidthParams) -> float:
    return axis_offset_radii_for_percentile(c.depth_percentile) if params.cylinder_axis_offset else 0.0


def _confidence(score: float, widths_m: np.ndarray, width_m: float, params: WidthParams) -> float:
    """Detection score × row coverage × row consistency, each 0..1 (1 = nothing doubtful)."""
    coverage = min(1.0, widths_m.size / params.full_confidence_rows)
    q25, q75 = np.percentile(widths_m, [25.0, 75.0])
    consistency = min(1.0, max(0.0, 1.0 - float(q75 - q25) / width_m)) if width_m > 0 else 0.0
    return float(score * coverage * consistency)


def width(frame: Frame, candidates: tuple[Candidate, ...], params: WidthParams) -> OpOutput:
    """Step 9: width, image x, camera-frame position and confidence of each instance.

    Fewer than `min_rows` measurable rows drops the instance (fix: the original reported 0).
    x_px is the median row centre (continuous convention), and the position is the trunk axis:
    `cylinder_axis_offset` puts it r·sqrt(1 − p²) behind the depth percentile p's surface.
    """
    intr = frame.intrinsics
    out: list[Candidate] = []
    reasons: dict[int, str] = {}
    metrics: dict[str, dict[int, float]] = {"width_m": {}, "rows_measured": {}, "rows_at_border": {},
                                            "lean_deg": {}, "confidence": {}}
    for c in candidates:
        rows, left, right, at_border = row_extents(c, frame.width_px)
        metrics["rows_measured"][c.index] = float(rows.size)
        metrics["rows_at_border"][c.index] = float(at_border)
        if rows.size < params.min_rows:
            reasons[c.index] = (f"only {rows.size} measurable mask rows < min_rows {params.min_rows} "
                                f"({at_border} rows touching the image's side border are not measured)")
            continue
        measured = measure_rows(c, intr, rows, left, right, params)
        width_m = float(np.percentile(measured.widths_m, params.percentile))
        x_px = float(np.median(measured.centre_px))
        theta = float(ray_angle_rad(optical_u(x_px), intr))
        axis_range_m = float(c.depth_m) / math.cos(theta) + _axis_offset(c, params) * width_m / 2.0
        confidence = _confidence(c.score, measured.widths_m, width_m, params)
        metrics["width_m"][c.index] = width_m
        metrics["lean_deg"][c.index] = float(np.degrees(np.median(np.arccos(measured.lean_factor))))
        metrics["confidence"][c.index] = confidence
        out.append(replace(c, rows=measured, width_m=width_m, x_px=x_px,
                           position_m=camera_point_m(theta, axis_range_m), confidence=confidence))
    _, removed = split_kept(candidates, reasons)
    return OpOutput(tuple(out), removed, metrics)


def width_correction(frame: Frame, candidates: tuple[Candidate, ...], params: WidthCorrectionParams) -> OpOutput:
    """Step 10: width' = scale·width + slope·|u − cx| + intercept, with u the trunk's image x.

    Fix: the offset is from the principal point cx, not from W/2 of an image cropped to a
    multiple of 32. A width the correction makes <= 0 drops the instance (it cannot be matched).
    """
    cx = frame.intrinsics.cx_px
    out: list[Candidate] = []
    reasons: dict[int, str] = {}
    before: dict[int, float] = {}
    after: dict[int, float] = {}
    for c in candidates:
        offset_px = abs(float(optical_u(c.x_px)) - cx)
        corrected = params.scale * float(c.width_m) + params.slope_m_per_px * offset_px + params.intercept_m
        before[c.index], after[c.index] = float(c.width_m), corrected
        if corrected <= 0.0:
            reasons[c.index] = f"corrected width {1000 * corrected:.1f} mm <= 0 (from {1000 * c.width_m:.1f} mm)"
            continue
        out.append(replace(c, width_m=corrected, width_before_correction_m=c.width_m))
    _, removed = split_kept(candidates, reasons)
    changed = any(abs(after[i] - before[i]) > 0.0 for i in before)
    return OpOutput(tuple(out), removed, {"width_before_m": before, "width_after_m": after},
                    applied=bool(removed) or changed)
