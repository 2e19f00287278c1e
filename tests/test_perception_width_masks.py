"""Steps 1-4 on small hand-made masks: segmentation, class filter, largest segment, overlap."""

from __future__ import annotations

import numpy as np
import pytest

from seetree_appliance.errors import FrameError
from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.width import ops_masks
from seetree_appliance.perception.width.geometry import Intrinsics
from seetree_appliance.perception.width.params import (ClassFilterParams, LargestSegmentParams, OverlapFilterParams,
                                                       SegmentationParams)
from seetree_appliance.perception.width.pipeline import check_frame

INTR = Intrinsics(40, 30, 60.0, 60.0, 19.5, 14.5)
FRAME = check_frame(np.zeros((30, 40, 3), np.uint8), np.full((30, 40), 1000, np.uint16), INTR)


def rect(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((30, 40), bool)
    m[r0:r1, c0:c1] = True
    return m


def det(mask: np.ndarray, cls: str = "trunk", score: float = 0.9, class_id: int = 2) -> Detection:
    return Detection(cls, class_id, score, (0.0, 0.0, 1.0, 1.0), mask)


def candidates(*dets: Detection):
    return ops_masks.segmentation(FRAME, list(dets), SegmentationParams(min_score=0.0)).candidates


def test_segmentation_drops_low_scores_and_empty_masks_and_keeps_input_indices():
    dets = [det(rect(0, 10, 0, 5), score=0.95), det(rect(0, 10, 10, 15), score=0.69),
            det(np.zeros((30, 40), bool)), det(rect(5, 20, 20, 25), cls="post", score=0.7)]
    out = ops_masks.segmentation(FRAME, dets, SegmentationParams(min_score=0.7))
    assert [c.index for c in out.candidates] == [0, 3]
    assert {r.index: r.reason for r in out.removed} == {1: "score 0.69 < min_score 0.70", 2: "empty mask"}
    c = out.candidates[1]
    assert (c.class_name, c.class_id, c.bbox, c.area_px) == ("post", 2, (5, 20, 20, 25), 75)
    assert [c.index for c in out.inputs] == [0, 1, 3]  # all drawable detections, for the picture


def test_segmentation_refuses_a_mask_of_another_frame_size():
    with pytest.raises(FrameError, match=r"detection 1: its mask is \(30, 41\)"):
        ops_masks.segmentation(FRAME, [det(rect(0, 5, 0, 5)), det(np.zeros((30, 41), bool))], SegmentationParams())


def test_segmentation_refuses_a_non_boolean_mask():
    with pytest.raises(FrameError, match="mask dtype uint8, expected bool"):
        ops_masks.segmentation(FRAME, [det(rect(0, 5, 0, 5).astype(np.uint8))], SegmentationParams())


def test_class_filter_keeps_only_the_listed_classes():
    cands = candidates(det(rect(0, 5, 0, 5)), det(rect(0, 5, 10, 15), cls="post"),
                       det(rect(0, 5, 20, 25), cls="sprinkler", class_id=1))
    out = ops_masks.class_filter(FRAME, cands, ClassFilterParams())
    assert [c.index for c in out.candidates] == [0, 1]
    assert [r.index for r in out.removed] == [2] and "'sprinkler'" in out.removed[0].reason
    only_trunks = ops_masks.class_filter(FRAME, cands, ClassFilterParams(keep_classes=("trunk",)))
    assert [c.index for c in only_trunks.candidates] == [0]


def test_largest_segment_keeps_the_biggest_component_and_records_the_rest():
    mask = rect(0, 20, 5, 8) | rect(2, 4, 20, 25)  # a 60-px trunk and a 10-px branch blob
    out = ops_masks.largest_segment(FRAME, candidates(det(mask)), LargestSegmentParams())
    c = out.candidates[0]
    assert out.applied is True
    assert (c.area_px, c.bbox) == (60, (0, 20, 5, 8))
    assert np.array_equal(c.mask, rect(0, 20, 5, 8))
    assert np.count_nonzero(c.discarded_mask) == 10
    assert out.metrics["components"][0] == 2 and out.metrics["discarded_px"][0] == 10


def test_largest_segment_leaves_a_single_component_alone():
    cands = candidates(det(rect(3, 9, 3, 9)))
    out = ops_masks.largest_segment(FRAME, cands, LargestSegmentParams())
    assert out.candidates[0] is cands[0] and out.applied is False


def test_diagonal_touch_is_one_component_with_8_connectivity_and_two_with_4():
    mask = rect(0, 5, 0, 5) | rect(5, 8, 5, 8)  # 25 px and 9 px touching at a corner
    eight = ops_masks.largest_segment(FRAME, candidates(det(mask)), LargestSegmentParams(connectivity=8))
    four = ops_masks.largest_segment(FRAME, candidates(det(mask)), LargestSegmentParams(connectivity=4))
    assert eight.candidates[0].area_px == 34
    assert four.candidates[0].area_px == 25


def test_overlap_filter_drops_the_lower_scoring_of_a_trunk_and_post_on_one_object():
    trunk = det(rect(0, 10, 0, 10), score=0.8)
    post = det(rect(0, 10, 3, 13), cls="post", score=0.9)  # IoU 70/130 = 0.54
    out = ops_masks.overlap_filter(FRAME, candidates(trunk, post), OverlapFilterParams())
    assert [c.index for c in out.candidates] == [1]
    assert out.removed[0].index == 0 and "IoU 0.54 with detection 1 (post" in out.removed[0].reason
    assert out.metrics["max_iou"] == {0: pytest.approx(70 / 130), 1: pytest.approx(70 / 130)}


def test_default_iou_threshold_makes_the_original_overlap_decisions():
    # the original's |A∩B|/(|A|+|B|) > 0.3; 10x10 squares shifted by 3 (70 px shared) and 5 (50)
    for shift, original_drops in ((3, 70 / 200 > 0.3), (5, 50 / 200 > 0.3)):
        a, b = det(rect(0, 10, 0, 10), score=0.9), det(rect(0, 10, shift, shift + 10), score=0.8)
        out = ops_masks.overlap_filter(FRAME, candidates(a, b), OverlapFilterParams())
        assert (len(out.candidates) == 1) is original_drops


def test_a_suppressed_mask_suppresses_nothing():
    a = det(rect(0, 10, 0, 10), score=0.9)
    b = det(rect(0, 10, 4, 14), score=0.8)  # overlaps a by IoU 60/140 = 0.43
    c = det(rect(0, 10, 8, 18), score=0.7)  # overlaps b by 60/140, a by 20/180
    out = ops_masks.overlap_filter(FRAME, candidates(a, b, c), OverlapFilterParams(max_iou=0.4))
    assert [x.index for x in out.candidates] == [0, 2]
    assert [r.index for r in out.removed] == [1]
