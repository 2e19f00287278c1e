"""Steps 9-10: width from the mask with lean correction, position and confidence, then the
additive width correction. Synthetic bars and cylinders with answers worked out by hand."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.width import ops_masks, ops_width
from seetree_appliance.perception.width.geometry import D435_COLOUR_848x480, Intrinsics
from seetree_appliance.perception.width.params import SegmentationParams, WidthCorrectionParams, WidthParams
from seetree_appliance.perception.width.pipeline import check_frame

H, W = 100, 200
INTR = Intrinsics(W, H, 600.0, 600.0, 99.5, 49.5)
FLAT = WidthParams(cylinder_axis_offset=False)


def frame(intr: Intrinsics = INTR, depth_mm: int = 1000):
    return check_frame(np.zeros((intr.height_px, intr.width_px, 3), np.uint8),
                       np.full((intr.height_px, intr.width_px), depth_mm, np.uint16), intr)


def measured(mask: np.ndarray, params: WidthParams = FLAT, *, depth_m: float = 1.0, percentile: float = 65.0,
             fr=None, score: float = 0.9):
    fr = fr if fr is not None else frame()
    det = Detection("trunk", 2, score, (0.0, 0.0, 1.0, 1.0), mask)
    (c,) = ops_masks.segmentation(fr, [det], SegmentationParams(min_score=0.0)).candidates
    return ops_width.width(fr, (replace(c, depth_m=depth_m, depth_percentile=percentile),), params)


def bar(r0: int, r1: int, c0: int, c1: int, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[r0:r1, c0:c1] = True
    return m


def leaning_bar(lean_deg: float, perpendicular_px: float, x0: float, rows: int = H) -> np.ndarray:
    """Pixels whose centres lie between two parallel lines leaning `lean_deg` from vertical."""
    chord = perpendicular_px / math.cos(math.radians(lean_deg))
    y = np.arange(rows)[:, None] + 0.5
    u = np.arange(W)[None, :] + 0.5
    left = x0 + math.tan(math.radians(lean_deg)) * y
    return (u >= left) & (u < left + chord)


def test_a_vertical_20_px_bar_at_1_m_with_fx_600_is_33_mm_wide():
    out = measured(bar(0, 100, 90, 110))
    c = out.candidates[0]
    assert c.width_m == pytest.approx(0.03333, abs=5e-5)
    assert c.x_px == 100.0  # centre of columns 90..109 in continuous pixels
    assert c.position_m == (pytest.approx(0.0, abs=1e-12), pytest.approx(1.0))
    assert out.metrics["rows_measured"][0] == 100 and out.metrics["lean_deg"][0] == 0.0


def test_cylinder_axis_offset_widens_and_pushes_back_by_the_depth_percentile_geometry():
    out = measured(bar(0, 100, 90, 110), WidthParams(), percentile=65.0)
    c = out.candidates[0]
    k = math.sqrt(1 - 0.65**2)
    s = math.sin(math.atan(10 / 600))
    radius = s / (1 - k * s)  # r = rho_surface sin(a) / (1 - k sin(a)) at rho_surface = 1 m
    assert c.width_m == pytest.approx(2 * radius, rel=1e-9)
    assert c.position_m[1] == pytest.approx(1.0 + k * radius, rel=1e-9)


def test_lean_correction_measures_across_a_leaning_trunk():
    upright = measured(bar(0, 100, 90, 110)).candidates[0].width_m
    out = measured(leaning_bar(20.0, 20.0, 60.0))
    c = out.candidates[0]
    assert out.metrics["lean_deg"][0] == pytest.approx(20.0, abs=1.0)
    assert c.width_m == pytest.approx(upright, rel=0.03)
    chord_width = upright / math.cos(math.radians(20.0))  # what the horizontal chord alone gives
    assert c.width_m < chord_width * 0.96
    assert np.all(c.rows.lean_factor < 0.95) and np.all(c.rows.lean_factor > 0.92)


def test_every_row_gets_a_width_and_short_masks_are_not_biased_low():
    # the original left the rows after the last full 15-row block at 0, so 30 rows gave half the width
    full = measured(bar(0, 100, 90, 110)).candidates[0]
    short = measured(bar(30, 60, 90, 110)).candidates[0]
    assert short.rows.widths_m.size == 30 and np.all(short.rows.widths_m > 0)
    assert short.width_m == pytest.approx(full.width_m, rel=1e-12)
    twelve = measured(bar(30, 42, 90, 110)).candidates[0]  # the original returned 0 at <= 15 rows
    assert twelve.width_m == pytest.approx(full.width_m, rel=1e-12)


def test_too_few_measurable_rows_drops_the_instance():
    out = measured(bar(30, 39, 90, 110))
    assert out.candidates == ()
    assert out.removed[0].reason.startswith("only 9 measurable mask rows < min_rows 10")


def test_rows_cut_by_the_side_border_are_not_measured_but_the_rest_are():
    mask = bar(0, 50, 0, 20) | bar(50, 100, 5, 25)
    out = measured(mask)
    c = out.candidates[0]
    assert out.metrics["rows_at_border"][0] == 50 and out.metrics["rows_measured"][0] == 50
    assert c.rows.rows_px.min() == 50
    # a row that starts at column 0 of the crop but not of the image is measured (the original
    # took leftmost column 0 as "empty row")
    inner = measured(bar(0, 100, 1, 21))
    assert inner.metrics["rows_measured"][0] == 100


def test_rows_missing_from_a_mask_are_skipped_not_measured_as_zero():
    out = measured(bar(0, 40, 90, 110) | bar(60, 100, 90, 110))
    assert out.metrics["rows_measured"][0] == 80
    assert out.candidates[0].width_m == pytest.approx(0.03333, abs=5e-5)


def test_an_off_axis_cylinder_gets_its_true_width_and_position():
    intr = Intrinsics(1280, 60, 600.0, 600.0, 639.5, 29.5)  # 94 deg wide, so 30 deg off-axis fits
    diameter, x, z = 0.08, -0.5, 0.9
    rho = math.hypot(x, z)
    alpha, centre = math.asin(diameter / 2 / rho), math.atan2(x, z)
    u_opt = np.arange(intr.width_px) + 0.0  # pixel centres, optical convention
    angle = np.arctan((u_opt - intr.cx_px) / intr.fx_px)
    columns = np.abs(angle - centre) < alpha
    mask = np.repeat(columns[None, :], intr.height_px, axis=0)
    front_z = (rho - diameter / 2) * math.cos(centre)  # percentile 0: the front, one radius from the axis
    fr = frame(intr, round(front_z * 1000))
    c = measured(mask, WidthParams(), depth_m=front_z, percentile=0.0, fr=fr).candidates[0]
    pixel_m = rho / intr.fx_px
    assert c.width_m == pytest.approx(diameter, abs=pixel_m)
    assert c.position_m == (pytest.approx(x, abs=0.005), pytest.approx(z, abs=0.005))
    # the original's uniform metres-per-pixel would make it ~13% wider
    uniform = np.count_nonzero(columns) * front_z / intr.fx_px
    assert uniform > diameter + 3 * pixel_m


def test_confidence_is_score_times_row_coverage_times_consistency():
    short = measured(bar(30, 60, 90, 110), WidthParams(cylinder_axis_offset=False, full_confidence_rows=60), score=0.8)
    assert short.candidates[0].confidence == pytest.approx(0.8 * 30 / 60)
    full = measured(bar(0, 100, 90, 110), score=0.8)
    assert full.candidates[0].confidence == pytest.approx(0.8)
    ragged = np.zeros((H, W), bool)
    for r in range(100):  # widths alternate 14 and 26 px: a ragged mask is less trustworthy
        ragged[r, 90:104 if r % 2 else 116] = True
    assert measured(ragged, score=0.8).candidates[0].confidence < 0.8 * 0.6


def corrected(params: WidthCorrectionParams, width_m: float, x_px: float):
    fr = frame(D435_COLOUR_848x480)
    det = Detection("trunk", 2, 0.9, (0.0, 0.0, 1.0, 1.0), bar(0, 480, 10, 20, (480, 848)))
    (c,) = ops_masks.segmentation(fr, [det], SegmentationParams(min_score=0.0)).candidates
    return ops_width.width_correction(fr, (replace(c, width_m=width_m, x_px=x_px),), params)


def test_width_correction_with_the_original_values_is_additive_from_the_principal_point():
    cx = D435_COLOUR_848x480.cx_px
    out = corrected(WidthCorrectionParams.original_2024(), 0.07, cx + 0.5 + 320.0)  # 320 px right of cx
    c = out.candidates[0]
    assert c.width_m == pytest.approx(0.07 - 0.000028 * 320 + 0.001)  # about -8 mm at the edge
    assert c.width_before_correction_m == 0.07 and out.applied is True
    left = corrected(WidthCorrectionParams.original_2024(), 0.07, cx + 0.5 - 320.0).candidates[0]
    assert left.width_m == pytest.approx(c.width_m)  # |u - cx|: symmetric


def test_width_correction_2023_scales_too():
    c = corrected(WidthCorrectionParams.original_2023(), 0.07, D435_COLOUR_848x480.cx_px + 0.5 + 100).candidates[0]
    assert c.width_m == pytest.approx(1.05791 * 0.07 - 2.0884e-5 * 100 - 0.006246)


def test_default_width_correction_changes_nothing():
    out = corrected(WidthCorrectionParams(), 0.07, 700.0)
    assert out.candidates[0].width_m == 0.07 and out.applied is False


def test_a_correction_that_makes_the_width_non_positive_drops_it():
    out = corrected(WidthCorrectionParams(intercept_m=-0.08), 0.07, 400.0)
    assert out.candidates == ()
    assert out.removed[0].reason == "corrected width -10.0 mm <= 0 (from 70.0 mm)"
