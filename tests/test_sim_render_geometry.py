"""The renderer's geometry against known answers: pixel widths, columns, depth, horizon, classes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from seetree_appliance.errors import DataError
from seetree_appliance.perception.width.geometry import (
    D435_COLOUR_640x480,
    D435_COLOUR_848x480,
)
from seetree_appliance.sim.render import CameraPose, RenderConfig, Renderer, Scene
from seetree_appliance.sim.render.scene import POST_HEIGHT_M, TREE_HEIGHT_M

ORIGIN = CameraPose(0.0, 0.0, 0.0)          # at the map origin, looking along +x; +y is image left


def exact(config: RenderConfig) -> RenderConfig:
    """No depth noise and no holes: the geometry alone."""
    return replace(config, depth_noise_sd_m_per_m2=0.0, edge_hole_prob=0.0, dark_hole_prob=0.0,
                   thin_hole_prob=0.0, leaf_hole_prob=0.0, dropout_prob=0.0)


def render_objects(xy, width_m, is_post=False, config=None, pose=ORIGIN, seed=0):
    scene = Scene.from_objects(xy, width_m, is_post, np.random.default_rng(seed), lean=False)
    return Renderer(scene, exact(config or RenderConfig())).render(pose)


@pytest.mark.parametrize("intr", [D435_COLOUR_848x480, D435_COLOUR_640x480])
@pytest.mark.parametrize("range_m, diameter_m", [(1.0, 0.07), (2.0, 0.1), (1.5, 0.2)])
def test_cylinder_straight_ahead_has_the_pinhole_width_and_depth(intr, range_m, diameter_m):
    frame = render_objects([[range_m, 0.0]], diameter_m, config=RenderConfig(intrinsics=intr))
    row = frame.reference_row_px
    columns = np.flatnonzero(frame.instance_id[row] == 1)
    r = diameter_m / 2
    expected_px = 2 * intr.fx_px * r / np.sqrt(range_m ** 2 - r ** 2)      # tangent rays; ~ fx d / z
    assert abs(columns.size - expected_px) <= 1.5
    assert abs(columns.mean() - intr.cx_px) <= 1.0
    centre = round(intr.cx_px)
    assert abs(int(frame.depth_mm[row, centre]) - 1000 * (range_m - r)) <= 2     # front surface, mm
    (truth,) = frame.instances
    assert truth.class_name == "tree" and truth.width_m == pytest.approx(diameter_m)
    assert truth.depth_m == pytest.approx(range_m, abs=1e-9)
    assert truth.x_position_px == pytest.approx(intr.cx_px, abs=1e-6)


def test_trunk_left_of_centre_appears_at_the_projected_column():
    intr = D435_COLOUR_848x480
    frame = render_objects([[2.0, 0.5]], 0.08)
    expected_u = intr.cx_px - intr.fx_px * 0.5 / 2.0
    (truth,) = frame.instances
    assert truth.x_position_px == pytest.approx(expected_u, abs=1e-6)
    columns = np.flatnonzero(frame.instance_id[frame.reference_row_px] == 1)
    assert abs(columns.mean() - expected_u) <= 1.0
    assert columns.max() < intr.cx_px - 100        # well left of the centre


def test_camera_yaw_turns_the_view():
    """Facing +y, a trunk on the +y axis is straight ahead and one on +x is out of view."""
    frame = render_objects([[0.0, 2.0], [2.0, 0.0]], 0.1, pose=CameraPose(0.0, 0.0, np.pi / 2))
    assert [i.object_index for i in frame.instances] == [0]
    assert frame.instances[0].x_position_px == pytest.approx(D435_COLOUR_848x480.cx_px, abs=1e-6)


def test_ground_below_the_horizon_and_sky_above():
    intr = D435_COLOUR_848x480
    config = RenderConfig()
    frame = render_objects(np.zeros((0, 2)), 0.1)
    horizon = intr.cy_px
    bottom = intr.height_px - 1
    expected_mm = 1000 * config.camera_height_m * intr.fy_px / (bottom - horizon)
    assert np.all(np.abs(frame.depth_mm[bottom].astype(float) - expected_mm) <= 2)   # flat ground: z = h fy / dv
    assert np.all(frame.depth_mm[: int(horizon) - 5] == 0)                          # sky: no depth
    sky = frame.bgr[:20].reshape(-1, 3).astype(float).mean(axis=0)
    ground = frame.bgr[-20:].reshape(-1, 3).astype(float).mean(axis=0)
    assert sky[0] > sky[2]                 # BGR: the sky is blue
    assert ground[1] > ground[0] and ground[1] > ground[2]   # grass is green
    assert frame.instances == ()


def test_camera_height_moves_the_ground():
    low = render_objects(np.zeros((0, 2)), 0.1, config=RenderConfig(camera_height_m=0.4))
    high = render_objects(np.zeros((0, 2)), 0.1, config=RenderConfig(camera_height_m=0.8))
    assert high.depth_mm[-1, 400] == pytest.approx(2 * low.depth_mm[-1, 400], abs=3)


def test_post_has_class_post_and_stands_taller_than_a_tree():
    frame = render_objects([[6.0, 0.5], [6.0, -0.5]], [0.11, 0.07], is_post=[True, False])
    by_index = {i.object_index: i for i in frame.instances}
    assert by_index[0].class_name == "post" and by_index[0].class_id == 1
    assert by_index[1].class_name == "tree" and by_index[1].class_id == 0
    top_rows = {k: np.flatnonzero((frame.instance_id == by_index[k].instance_id).any(axis=1)).min() for k in (0, 1)}
    intr = D435_COLOUR_848x480
    for k, height_m in ((0, POST_HEIGHT_M), (1, TREE_HEIGHT_M)):
        assert abs(top_rows[k] - (intr.cy_px - intr.fy_px * (height_m - 0.6) / 6.0)) <= 2


def test_lean_moves_the_axis_with_height():
    scene = Scene.from_objects([[1.5, 0.0]], 0.08, False, np.random.default_rng(3))
    assert np.hypot(*scene.lean_xy[0]) > 0
    frame = Renderer(scene, exact(RenderConfig())).render(ORIGIN)
    rows = [40, 440]
    centres = [np.flatnonzero(frame.instance_id[v] == 1).mean() for v in rows]
    lean_right_m = -scene.lean_xy[0, 1]                 # image right is -y here
    heights = [0.6 - (v - D435_COLOUR_848x480.cy_px) * 1.5 / D435_COLOUR_848x480.fy_px for v in rows]
    expected_shift_px = D435_COLOUR_848x480.fx_px * lean_right_m * (heights[0] - heights[1]) / 1.5
    assert centres[0] - centres[1] == pytest.approx(expected_shift_px, abs=2.0)


def test_instance_pixels_are_the_kernel_cylinder_hits():
    frame = render_objects([[1.2, 0.0], [3.0, 0.2]], 0.09)
    assert set(np.unique(frame.instance_id)) == {0, 1, 2}
    counts = {i.instance_id: i.pixel_count for i in frame.instances}
    assert counts[1] == int((frame.instance_id == 1).sum())
    assert counts[2] == int((frame.instance_id == 2).sum()) > 0


def test_bad_presets_raise_clear_errors():
    with pytest.raises(DataError, match="unknown intrinsics preset '1024x768'"):
        RenderConfig.from_presets("1024x768")
    with pytest.raises(DataError, match="unknown lighting preset 'dusk'"):
        RenderConfig.from_presets("848x480", "dusk")
    with pytest.raises(DataError, match="camera_height_m"):
        RenderConfig(camera_height_m=-1.0)
