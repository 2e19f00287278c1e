"""Steps 7-8: the edge filter and the position filter, at and around their limits."""

from __future__ import annotations

import numpy as np
import pytest

from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.width import ops_filters, ops_masks
from seetree_appliance.perception.width.geometry import Intrinsics
from seetree_appliance.perception.width.params import EdgeFilterParams, PositionFilterParams, SegmentationParams
from seetree_appliance.perception.width.pipeline import check_frame

H, W = 100, 200  # edge zones: int(0.05 * 200) = 10 columns each side
FRAME = check_frame(np.zeros((H, W, 3), np.uint8), np.full((H, W), 1000, np.uint16),
                    Intrinsics(W, H, 200.0, 200.0, 99.5, 49.5))


def bar(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[r0:r1, c0:c1] = True
    return m


def cands(*masks: np.ndarray):
    dets = [Detection("trunk", 2, 0.9, (0.0, 0.0, 1.0, 1.0), m) for m in masks]
    return ops_masks.segmentation(FRAME, dets, SegmentationParams(min_score=0.0)).candidates


def test_an_instance_cut_by_the_image_edge_is_removed():
    at_left = bar(0, 100, 0, 20)  # half its pixels in the left zone
    at_right = bar(0, 100, 185, 200)  # 10 of its 15 columns in the right zone
    middle = bar(0, 100, 90, 110)
    out = ops_filters.edge_filter(FRAME, cands(at_left, at_right, middle), EdgeFilterParams())
    assert [c.index for c in out.candidates] == [2]
    assert out.metrics["fraction_in_edge"] == {0: 0.5, 1: pytest.approx(10 / 15), 2: 0.0}
    assert out.removed[0].reason == "50% of the mask lies in the 10-px edge zones > max_fraction_in_edge 10%"


def test_edge_fraction_counts_both_zones_together_and_exactly_the_limit_is_kept():
    # one column in each zone out of 21: 9.5% in both zones together, within the 10% limit
    wide = bar(0, 100, 9, 29) | bar(0, 100, 190, 191)
    out = ops_filters.edge_filter(FRAME, cands(wide), EdgeFilterParams())
    assert out.metrics["fraction_in_edge"][0] == pytest.approx(200 / 2100)
    assert len(out.candidates) == 1
    strict = ops_filters.edge_filter(FRAME, cands(wide), EdgeFilterParams(max_fraction_in_edge=0.09))
    assert strict.candidates == ()


def test_position_limits_truncate_like_the_original():
    assert ops_filters.position_limits_px(480, PositionFilterParams()) == (240, 312)


def test_position_filter_keeps_a_trunk_from_the_middle_to_the_bottom():
    out = ops_filters.position_filter(FRAME, cands(bar(10, 100, 50, 60)), PositionFilterParams())
    assert len(out.candidates) == 1
    assert out.metrics["rows_from_bottom"][0] == 0.0  # touches the bottom row (the original said 1)
    assert out.metrics["rows_from_top"][0] == 10.0


def test_position_filter_drops_a_canopy_blob_high_in_the_frame():
    out = ops_filters.position_filter(FRAME, cands(bar(0, 40, 50, 60)), PositionFilterParams())
    assert out.candidates == ()
    assert out.removed[0].reason == "its bottom is 60 rows above the image bottom (limit < 50)"


def test_position_filter_drops_a_low_stub():
    out = ops_filters.position_filter(FRAME, cands(bar(70, 100, 50, 60)), PositionFilterParams())
    assert out.candidates == ()
    assert out.removed[0].reason == "its top is 70 rows below the image top (limit < 65)"


def test_position_filter_boundaries_are_exclusive():
    # bottom row 50 is 49 rows above the bottom (kept); bottom row 49 is 50 rows above (dropped)
    kept, dropped = cands(bar(0, 51, 10, 20), bar(0, 50, 30, 40))
    out = ops_filters.position_filter(FRAME, (kept, dropped), PositionFilterParams())
    assert [c.index for c in out.candidates] == [0]
    top_kept, top_dropped = cands(bar(64, 100, 10, 20), bar(65, 100, 30, 40))
    out = ops_filters.position_filter(FRAME, (top_kept, top_dropped), PositionFilterParams())
    assert [c.index for c in out.candidates] == [0]
