"""The per-operation pictures: right size and type, and they show what each operation did."""

from __future__ import annotations

import numpy as np
import pytest

from seetree_appliance.perception.detection import Detection
from seetree_appliance.perception.width import OPERATION_NAMES, WidthPipelineParams, run_frame
from seetree_appliance.perception.width.geometry import Intrinsics
from seetree_appliance.perception.width.params import DepthParams, EdgeFilterParams
from seetree_appliance.perception.width.visualize import REMOVED_RGB, depth_colour, visualize_all, visualize_step

H, W = 120, 200
INTR = Intrinsics(W, H, 200.0, 200.0, 99.5, 59.5)


def bar(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[r0:r1, c0:c1] = True
    return m


@pytest.fixture(scope="module")
def frame():
    rgb = np.full((H, W, 3), 60, np.uint8)
    depth = np.full((H, W), 1000, np.uint16)
    dets = [Detection("trunk", 2, 0.9, (90.0, 20.0, 110.0, 120.0), bar(20, 120, 90, 110)),
            Detection("post", 0, 0.9, (0.0, 20.0, 12.0, 120.0), bar(20, 120, 0, 12))]  # at the left edge
    params = WidthPipelineParams(depth=DepthParams(min_points=50), intrinsics=INTR)
    result = run_frame(rgb, depth, dets, params)
    assert [t.detection_index for t in result.trunks] == [0]
    return rgb, depth, result


def test_every_operation_gets_an_rgb_picture_and_the_frame_is_untouched(frame):
    rgb, depth, result = frame
    before = rgb.copy()
    images = visualize_all(result, rgb, depth)
    assert list(images) == list(OPERATION_NAMES)
    for name, img in images.items():
        assert img.shape == (H, W, 3) and img.dtype == np.uint8, name
        assert np.any(img != rgb), name
    assert np.array_equal(rgb, before)


def test_the_edge_filter_crosses_out_the_instance_it_removed(frame):
    rgb, depth, result = frame
    img = visualize_step(result, "edge_filter", rgb, depth)
    # the cross runs corner to corner over the removed post's box (rows 20..119, columns 0..11)
    rows = np.arange(30, 110)
    diagonal = img[rows, np.round((rows - 20) * 11 / 99).astype(int)]
    assert np.mean(np.all(diagonal == REMOVED_RGB, axis=1)) > 0.8
    kept_column = img[60:100, 100]  # the kept trunk is tinted blue, not crossed
    assert np.all(kept_column[:, 2] > kept_column[:, 0])


def test_the_width_picture_draws_the_measured_width_across_the_trunk(frame):
    rgb, depth, result = frame
    img = visualize_step(result, "width", rgb, depth)
    magenta = np.all(img == (255, 0, 255), axis=2)
    rows, cols = np.nonzero(magenta)
    assert rows.size > 0 and cols.min() == 90 and cols.max() == 109


def test_the_depth_picture_darkens_the_ignore_bands(frame):
    rgb, depth, result = frame
    img = visualize_step(result, "depth_percentile", rgb, depth).astype(int)
    # rows 0..59 and 96..119 are ignored for depth; these background patches carry no labels
    used = img[65:90, 150:].mean()
    assert img[5:55, 150:].mean() * 2.5 < used and img[97:104, 150:].mean() * 2.5 < used


def test_an_operation_that_was_switched_off_only_gets_a_caption():
    rgb = np.full((H, W, 3), 60, np.uint8)
    depth = np.full((H, W), 1000, np.uint16)
    dets = [Detection("trunk", 2, 0.9, (90.0, 20.0, 110.0, 120.0), bar(20, 120, 90, 110))]
    params = WidthPipelineParams(depth=DepthParams(min_points=50), edge_filter=EdgeFilterParams(include=False),
                                 intrinsics=INTR)
    result = run_frame(rgb, depth, dets, params)
    img = visualize_step(result, "edge_filter", rgb, depth)
    changed_rows = np.nonzero(np.any(img != rgb, axis=(1, 2)))[0]
    assert changed_rows.size > 0 and changed_rows.max() < 20  # the caption at the top, nothing else


def test_depth_colours_near_red_far_blue_invalid_black():
    depth = np.array([[0, 500, 3000, 6000]], np.uint16)
    img = depth_colour(depth, 0.001)
    assert img[0, 0].tolist() == [0, 0, 0]
    assert img[0, 1, 0] > img[0, 1, 2]  # 0.5 m: red
    assert img[0, 2, 2] > img[0, 2, 0] and img[0, 2].tolist() == img[0, 3].tolist()  # clipped at 3 m
