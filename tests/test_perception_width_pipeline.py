"""The whole trunk-width pipeline on a synthetic 848x480 RGB-D frame, and the frame checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from seetree_appliance.errors import FrameError
from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.width import (D435_COLOUR_848x480, OPERATION_NAMES, Intrinsics, OverlapFilterParams,
                                                WidthPipeline, WidthPipelineParams, check_frame, run_frame)
from seetree_appliance.perception.width.params import EdgeFilterParams, SegmentationParams

INTR = D435_COLOUR_848x480
H, W = INTR.height_px, INTR.width_px
TRUNK_DIAMETER_M, TRUNK_X_M, TRUNK_Z_M = 0.075, 0.15, 1.3


def render_cylinder(depth_mm: np.ndarray, diameter_m: float, x_m: float, z_m: float, rows: slice) -> np.ndarray:
    """Ray-trace a vertical cylinder into the depth image; its mask (pixel centres that hit it)."""
    u = (np.arange(W) - INTR.cx_px) / INTR.fx_px  # ray direction (u, 1) per column
    along = u * x_m + z_m
    norm2 = u * u + 1.0
    disc = along**2 - norm2 * (x_m**2 + z_m**2 - (diameter_m / 2) ** 2)
    hit = disc > 0
    z_hit = (along - np.sqrt(np.where(hit, disc, 0.0))) / norm2  # nearest intersection; z = t
    mask = np.zeros((H, W), bool)
    mask[rows, hit] = True
    depth_mm[rows, hit] = np.round(z_hit[hit] * 1000).astype(np.uint16)
    return mask


def box_mask(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[r0:r1, c0:c1] = True
    return m


def det(mask: np.ndarray, cls: str = "trunk", score: float = 0.9, class_id: int = 2) -> Detection:
    rows, cols = np.nonzero(mask)
    box = (float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1))
    return Detection(cls, class_id, score, box, mask)


def scene() -> tuple[np.ndarray, np.ndarray, list[Detection]]:
    """One good trunk and one detection for each operation to remove (index = the operation)."""
    depth = np.full((H, W), 4200, np.uint16)  # the next row, beyond the depth cut-off
    rgb = np.full((H, W, 3), 70, np.uint8)
    trunk = render_cylinder(depth, TRUNK_DIAMETER_M, TRUNK_X_M, TRUNK_Z_M, slice(60, H))
    leaf = box_mask(150, 160, 540, 548)  # a separate leaf blob inside the trunk's detection
    depth[leaf] = 1100
    far = render_cylinder(depth, 0.07, -0.5, 2.6, slice(80, H))
    edge = box_mask(100, H, 0, 26)
    depth[edge] = 1000
    stub = box_mask(330, H, 650, 670)
    depth[stub] = 1200
    shadow = box_mask(60, H, 200, 230)  # an IR shadow: no valid depth under the mask
    depth[shadow] = 0
    rgb[trunk] = (120, 90, 60)
    trunk_as_post = trunk | np.roll(trunk, 2, axis=1)
    detections = [
        det(trunk | leaf, score=0.92),  # 0: kept; step 3 cuts the leaf off
        det(box_mask(100, H, 100, 120), score=0.5),  # 1: segmentation (score)
        det(box_mask(400, H, 570, 590), cls="sprinkler", class_id=1),  # 2: class filter
        det(trunk_as_post, cls="post", score=0.8, class_id=0),  # 3: overlap with 0
        det(shadow),  # 4: depth percentile (no valid points)
        det(far),  # 5: depth filter
        det(edge),  # 6: edge filter
        det(stub),  # 7: position filter
    ]
    return rgb, depth, detections


def test_end_to_end_keeps_only_the_good_trunk_with_its_true_width_and_position():
    rgb, depth, detections = scene()
    result = run_frame(rgb, depth, detections, WidthPipelineParams())
    (t,) = result.trunks
    assert (t.detection_index, t.class_name, t.class_id, t.class_code) == (0, "trunk", 2, 0)
    pixel_m = TRUNK_Z_M / INTR.fx_px
    assert t.width_m == pytest.approx(TRUNK_DIAMETER_M, abs=pixel_m)
    assert t.position_m == (pytest.approx(TRUNK_X_M, abs=0.005), pytest.approx(TRUNK_Z_M, abs=0.005))
    expected_u = INTR.cx_px + INTR.fx_px * TRUNK_X_M / TRUNK_Z_M + 0.5  # continuous convention
    assert t.x_px == pytest.approx(expected_u, abs=1.0)
    assert TRUNK_Z_M - TRUNK_DIAMETER_M / 2 < t.depth_m < TRUNK_Z_M
    assert 0.85 < t.confidence <= 0.92


def test_each_operation_removes_the_detection_made_for_it():
    rgb, depth, detections = scene()
    result = run_frame(rgb, depth, detections)
    removed = {s.name: [r.index for r in s.removed] for s in result.operations}
    assert removed == {"segmentation": [1], "class_filter": [2], "largest_segment": [], "overlap_filter": [3],
                       "depth_percentile": [4], "depth_filter": [5], "edge_filter": [6], "position_filter": [7],
                       "width": [], "width_correction": []}
    cut = result.stats("largest_segment")
    assert cut.applied and cut.metrics["discarded_px"][0] == 80
    assert [s.name for s in result.operations] == list(OPERATION_NAMES)
    assert [(s.instances_in, s.instances_out) for s in result.operations][:4] == [(8, 7), (7, 6), (6, 6), (6, 5)]


def test_switching_filters_off_lets_their_detections_through_to_later_operations():
    rgb, depth, detections = scene()
    params = WidthPipelineParams(overlap_filter=OverlapFilterParams(include=False),
                                 edge_filter=EdgeFilterParams(include=False))
    result = run_frame(rgb, depth, detections, params)
    assert sorted(t.detection_index for t in result.trunks) == [0, 3]  # the post duplicate survives
    assert not result.stats("overlap_filter").called and not result.stats("overlap_filter").included
    # the edge instance now reaches the width step, whose rows all touch column 0
    assert [r.index for r in result.stats("width").removed] == [6]


def test_once_nothing_is_left_the_remaining_operations_are_not_called():
    rgb, depth, detections = scene()
    params = WidthPipelineParams(segmentation=SegmentationParams(min_score=0.99))
    result = run_frame(rgb, depth, detections, params)
    assert result.trunks == ()
    assert [s.called for s in result.operations] == [True] + [False] * 9
    assert all(s.seconds == 0.0 for s in result.operations[1:])


def test_timings_are_per_operation_and_within_the_total():
    rgb, depth, detections = scene()
    result = run_frame(rgb, depth, detections)
    timings = result.timings_s
    assert list(timings) == list(OPERATION_NAMES)
    assert all(v > 0 for v in timings.values())
    assert sum(timings.values()) <= result.total_seconds
    summary = result.summary()
    assert summary["trunks"][0]["class"] == "trunk" and summary["removed"]["edge_filter"] == 1
    assert set(summary["ms"]) == set(OPERATION_NAMES)


def test_the_pipeline_calls_its_segmenter_when_no_detections_are_given():
    rgb, depth, detections = scene()

    class FakeSegmenter:
        calls = 0

        def segment(self, image):
            FakeSegmenter.calls += 1
            assert image is rgb
            return detections

    result = WidthPipeline(segmenter=FakeSegmenter()).run(rgb, depth)
    assert FakeSegmenter.calls == 1 and [t.detection_index for t in result.trunks] == [0]


def test_an_empty_frame_is_refused_with_a_clear_message():
    with pytest.raises(FrameError, match="depth image is empty .*truncated in transfer"):
        run_frame(np.zeros((H, W, 3), np.uint8), np.zeros((0, W), np.uint16), [])
    with pytest.raises(FrameError, match="colour image is empty"):
        run_frame(np.zeros((0, 0, 3), np.uint8), np.zeros((H, W), np.uint16), [])


def test_a_truncated_depth_image_is_refused():
    with pytest.raises(FrameError, match=r"depth image is 200x848 .* colour image is 480x848. A truncated frame"):
        run_frame(np.zeros((H, W, 3), np.uint8), np.zeros((200, W), np.uint16), [])


@pytest.mark.parametrize(("rgb", "depth", "message"), [
    (np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.float32), "not uint16"),
    (np.zeros((H, W, 3), np.uint8), np.zeros((H, W, 1), np.uint16), "not uint16 \\(height, width\\)"),
    (np.zeros((H, W, 3), np.float32), np.zeros((H, W), np.uint16), "not uint8"),
    (np.zeros((H, W), np.uint8), np.zeros((H, W), np.uint16), "not uint8 \\(height, width, 3\\)"),
    ([[1, 2]], np.zeros((H, W), np.uint16), "is a list, not a numpy array"),
])
def test_wrong_types_and_shapes_are_refused(rgb, depth, message):
    with pytest.raises(FrameError, match=message):
        check_frame(rgb, depth, None)


def test_a_frame_size_without_intrinsics_is_refused_and_given_ones_must_match():
    rgb, depth = np.zeros((720, 1280, 3), np.uint8), np.zeros((720, 1280), np.uint16)
    with pytest.raises(FrameError, match="no D435 preset for that size"):
        check_frame(rgb, depth, None)
    with pytest.raises(FrameError, match="intrinsics \\(D435 preset 848x480\\) are for 848x480"):
        check_frame(rgb, depth, INTR)
    own = Intrinsics(1280, 720, 920.0, 920.0, 639.5, 359.5)
    assert check_frame(rgb, depth, own).intrinsics is own


def test_the_preset_is_picked_by_frame_size():
    frame = check_frame(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.uint16), None)
    assert frame.intrinsics.width_px == 640 and math.isclose(frame.intrinsics.cx_px, 324.622)
