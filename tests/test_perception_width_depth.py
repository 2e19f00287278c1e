"""Steps 5-6: depth percentile with ignore bands and a minimum of points, and the depth cut-off."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.width import ops_depth, ops_masks
from seetree_appliance.perception.width.geometry import Intrinsics
from seetree_appliance.perception.width.params import DepthFilterParams, DepthParams, SegmentationParams
from seetree_appliance.perception.width.pipeline import check_frame

H, W = 100, 60
INTR = Intrinsics(W, H, 60.0, 60.0, 29.5, 49.5)
# 100 rows: with the default bands, depth uses rows 50..79 only


def frame(depth_mm: np.ndarray):
    return check_frame(np.zeros((H, W, 3), np.uint8), depth_mm.astype(np.uint16), INTR)


def cands(fr, *masks: np.ndarray):
    dets = [Detection("trunk", 2, 0.9, (0.0, 0.0, 1.0, 1.0), m) for m in masks]
    return ops_masks.segmentation(fr, dets, SegmentationParams(min_score=0.0)).candidates


def bar(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[r0:r1, c0:c1] = True
    return m


def test_band_rows_truncate_like_the_original():
    assert ops_depth.depth_band_rows(100, DepthParams()) == (50, 80)
    assert ops_depth.depth_band_rows(480, DepthParams()) == (240, 384)


def test_depth_ignores_the_top_and_bottom_bands():
    depth = np.zeros((H, W))
    depth[:50] = 500  # canopy and ground would pull the depth off the trunk
    depth[50:80] = 1000
    depth[80:] = 3000
    fr = frame(depth)
    out = ops_depth.depth_percentile(fr, cands(fr, bar(0, 100, 10, 30)), DepthParams(min_points=10))
    c = out.candidates[0]
    assert c.depth_m == pytest.approx(1.0)
    assert c.depth_points == 30 * 20 and out.metrics["depth_points"][0] == 600


def test_depth_is_the_percentile_of_the_valid_values_only():
    depth = np.zeros((H, W))
    ramp = 1000 + np.arange(30 * 20).reshape(30, 20)  # 1000..1599 mm, one value per pixel
    depth[50:80, 10:30] = ramp
    depth[50:80, 10:15] = 0  # invalid pixels: must not drag the percentile to 0
    fr = frame(depth)
    out = ops_depth.depth_percentile(fr, cands(fr, bar(0, 100, 10, 30)), DepthParams(min_points=10, percentile=65.0))
    valid = ramp[:, 5:]
    assert out.candidates[0].depth_points == valid.size
    assert out.candidates[0].depth_m == pytest.approx(np.percentile(valid, 65.0) / 1000)
    assert out.candidates[0].depth_percentile == 65.0


def test_too_few_valid_depth_points_drops_the_instance():
    depth = np.zeros((H, W))
    depth[50:80, 10:14] = 1200  # 120 valid points under a 600-px band
    fr = frame(depth)
    out = ops_depth.depth_percentile(fr, cands(fr, bar(0, 100, 10, 30), bar(0, 100, 40, 50)),
                                     DepthParams(min_points=121))
    assert out.candidates == ()
    reasons = {r.index: r.reason for r in out.removed}
    assert reasons[0] == "only 120 valid depth points under the mask between the ignore bands < min_points 121"
    assert reasons[1].startswith("only 0 valid depth points")
    kept = ops_depth.depth_percentile(fr, cands(fr, bar(0, 100, 10, 30)), DepthParams(min_points=120))
    assert kept.candidates[0].depth_m == pytest.approx(1.2)


def test_a_mask_entirely_in_the_ignore_bands_has_no_depth():
    fr = frame(np.full((H, W), 1000))
    out = ops_depth.depth_percentile(fr, cands(fr, bar(0, 50, 10, 30), bar(80, 100, 40, 50)), DepthParams(min_points=1))
    assert out.candidates == ()
    assert all("no mask pixels between the depth ignore bands (rows 50 to 79)" == r.reason for r in out.removed)


def test_depth_scale_is_taken_from_the_intrinsics():
    intr = replace(INTR, depth_scale_m_per_unit=0.000125)  # a D435 set to 1/8 mm units
    fr = check_frame(np.zeros((H, W, 3), np.uint8), np.full((H, W), 8000, np.uint16), intr)
    out = ops_depth.depth_percentile(fr, cands(fr, bar(0, 100, 10, 30)), DepthParams(min_points=1))
    assert out.candidates[0].depth_m == pytest.approx(1.0)


def test_depth_filter_keeps_strictly_nearer_than_the_limit():
    fr = frame(np.full((H, W), 1000))
    near, far = cands(fr, bar(0, 100, 10, 20), bar(0, 100, 30, 40))
    out = ops_depth.depth_filter(fr, (replace(near, depth_m=1.999), replace(far, depth_m=2.0)), DepthFilterParams())
    assert [c.index for c in out.candidates] == [0]
    assert out.removed[0].reason == "depth 2.00 m >= max_depth_m 2.00 m"
