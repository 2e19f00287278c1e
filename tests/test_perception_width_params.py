"""The width pipeline's settings: a bad value is a ConfigError naming its section and key."""

from __future__ import annotations

import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.perception.width.params import (ORIGINAL_MAX_IOU, ClassFilterParams, DepthFilterParams,
                                                       DepthParams, EdgeFilterParams, LargestSegmentParams,
                                                       OverlapFilterParams, PositionFilterParams, SegmentationParams,
                                                       WidthCorrectionParams, WidthParams, WidthPipelineParams)


@pytest.mark.parametrize(("cls", "kwargs", "section", "key", "problem"), [
    (SegmentationParams, {"min_score": 1.5}, "segmentation", "min_score", "must be >= 0.0 and <= 1.0 (got 1.5)"),
    (ClassFilterParams, {"keep_classes": ("tree",)}, "class_filter", "keep_classes", "unknown class 'tree'"),
    (ClassFilterParams, {"keep_classes": ()}, "class_filter", "keep_classes", "needs at least one"),
    (LargestSegmentParams, {"connectivity": 6}, "largest_segment", "connectivity", "must be 4 or 8 (got 6)"),
    (OverlapFilterParams, {"max_iou": 0.0}, "overlap_filter", "max_iou", "must be > 0.0"),
    (OverlapFilterParams, {"include": "yes"}, "overlap_filter", "include", "must be true or false (got 'yes')"),
    (DepthParams, {"percentile": 101.0}, "depth", "percentile", "(got 101.0)"),
    (DepthParams, {"min_points": 500.0}, "depth", "min_points", "must be a whole number (got 500.0)"),
    (DepthParams, {"min_points": 0}, "depth", "min_points", "must be >= 1 (got 0)"),
    (DepthParams, {"top_ignore_fraction": 0.6, "bottom_ignore_fraction": 0.4}, "depth", "bottom_ignore_fraction",
     "no rows are left for depth"),
    (DepthFilterParams, {"max_depth_m": -1.0}, "depth_filter", "max_depth_m", "must be > 0.0"),
    (DepthFilterParams, {"max_depth_m": float("inf")}, "depth_filter", "max_depth_m", "finite number"),
    (EdgeFilterParams, {"edge_fraction": 0.5}, "edge_filter", "edge_fraction", "must be >= 0.0 and < 0.5"),
    (EdgeFilterParams, {"max_fraction_in_edge": "0.1"}, "edge_filter", "max_fraction_in_edge", "finite number"),
    (PositionFilterParams, {"top_fraction": 0.0}, "position_filter", "top_fraction", "must be > 0.0"),
    (WidthParams, {"segment_length_rows": 1}, "width", "segment_length_rows", "must be >= 2 (got 1)"),
    (WidthParams, {"min_rows": True}, "width", "min_rows", "whole number"),
    (WidthParams, {"percentile": -5.0}, "width", "percentile", "(got -5.0)"),
    (WidthCorrectionParams, {"slope_m_per_px": 0.5}, "width_correction", "slope_m_per_px", "(got 0.5)"),
    (WidthCorrectionParams, {"scale": 0.0}, "width_correction", "scale", "must be > 0.0"),
])
def test_a_bad_value_names_the_section_and_key(cls, kwargs, section, key, problem):
    with pytest.raises(ConfigError) as err:
        cls(**kwargs)
    assert (err.value.section, err.value.key) == (f"perception.width.{section}", key)
    assert problem in str(err.value)


def test_errors_name_the_file_the_settings_came_from():
    with pytest.raises(ConfigError, match=r"^config file appliance.toml, section \[perception.width.depth\], "
                                          r"key 'percentile': must be"):
        DepthParams(percentile=150.0, source="appliance.toml")


def test_the_aggregate_refuses_a_section_of_the_wrong_kind():
    with pytest.raises(ConfigError, match="key 'depth': must be a DepthParams \\(got EdgeFilterParams\\)"):
        WidthPipelineParams(depth=EdgeFilterParams())
    with pytest.raises(ConfigError, match="key 'intrinsics': must be an Intrinsics"):
        WidthPipelineParams(intrinsics=(600.0, 600.0))


def test_defaults_are_the_originals_where_the_meaning_did_not_change():
    p = WidthPipelineParams()
    assert p.segmentation.min_score == 0.7 and p.depth.percentile == 65.0 and p.depth.min_points == 500
    assert (p.depth.top_ignore_fraction, p.depth.bottom_ignore_fraction) == (0.5, 0.2)
    assert p.depth_filter.max_depth_m == 2.0
    assert (p.edge_filter.edge_fraction, p.edge_filter.max_fraction_in_edge) == (0.05, 0.1)
    assert (p.position_filter.bottom_fraction, p.position_filter.top_fraction) == (0.5, 0.65)
    assert (p.width.segment_length_rows, p.width.percentile) == (15, 50.0)
    # the overlap test is IoU now; 3/7 is the original's 0.3 of |A∩B|/(|A|+|B|)
    assert ORIGINAL_MAX_IOU == pytest.approx(3 / 7) and p.overlap_filter.max_iou == ORIGINAL_MAX_IOU
    # the width correction is neutral: the original's slope undid a stretch step 9 no longer has
    assert (p.width_correction.scale, p.width_correction.slope_m_per_px, p.width_correction.intercept_m) == (1, 0, 0)
    assert WidthCorrectionParams.original_2024().slope_m_per_px == -0.000028


def test_a_single_class_name_is_taken_as_a_one_element_tuple():
    assert ClassFilterParams(keep_classes="trunk").keep_classes == ("trunk",)
