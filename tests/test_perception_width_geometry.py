"""Camera intrinsics and the width geometry: presets, validation, tangent-ray diameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.perception.width.geometry import (D435_COLOUR_640x480, D435_COLOUR_848x480, Intrinsics,
                                                         axis_offset_radii_for_percentile, camera_point_m,
                                                         cylinder_diameter_m, optical_u, preset_for, ray_angle_rad)


def test_d435_presets_match_the_stream_sizes_and_field_of_view():
    assert preset_for(848, 480) is D435_COLOUR_848x480
    assert preset_for(640, 480) is D435_COLOUR_640x480
    assert preset_for(1280, 720) is None
    # the 848-wide stream is the D435's ~69 deg; the 640 crop is the original's ~55 deg
    assert D435_COLOUR_848x480.hfov_deg == pytest.approx(69.7, abs=0.5)
    assert D435_COLOUR_640x480.hfov_deg == pytest.approx(55.0, abs=0.6)
    assert D435_COLOUR_848x480.cx_px - D435_COLOUR_640x480.cx_px == pytest.approx(104.0)


def test_scaled_intrinsics_keep_the_principal_point_on_the_same_scene_ray():
    half = D435_COLOUR_848x480.scaled(0.5)
    assert (half.width_px, half.height_px) == (424, 240)
    assert half.fx_px == pytest.approx(608.389 / 2)
    # a pixel edge at full size and the same edge at half size see the same ray
    edge_full, edge_half = 700.0, 350.0  # continuous coordinates of one point of the scene
    assert float(ray_angle_rad(optical_u(edge_half), half)) == pytest.approx(
        float(ray_angle_rad(optical_u(edge_full), D435_COLOUR_848x480)), abs=1e-12)


@pytest.mark.parametrize(("key", "kwargs"), [
    ("fx_px", {"fx_px": 0.0}),
    ("fy_px", {"fy_px": float("nan")}),
    ("cx_px", {"cx_px": 500.0}),
    ("width_px", {"width_px": 0}),
    ("depth_scale_m_per_unit", {"depth_scale_m_per_unit": -0.001}),
])
def test_bad_intrinsics_name_the_field(key, kwargs):
    values = {"width_px": 200, "height_px": 100, "fx_px": 600.0, "fy_px": 600.0, "cx_px": 99.5, "cy_px": 49.5}
    values.update(kwargs)
    with pytest.raises(ConfigError) as err:
        Intrinsics(**values)
    assert repr(key) in str(err.value) and "camera_info" in str(err.value)


def test_numpy_numbers_are_accepted_as_camera_info_values():
    intr = Intrinsics(np.int64(640), np.int64(480), np.float32(615.0), np.float64(615.0), 319.5, 239.5)
    assert intr.hfov_deg == pytest.approx(2 * math.degrees(math.atan(320 / 615)))


def test_a_20_px_bar_at_1_m_with_fx_600_is_33_mm_wide():
    intr = Intrinsics(200, 100, 600.0, 600.0, 99.5, 49.5)
    # columns 90..109: left edge 89.5, right edge 109.5 in the optical convention
    left, right = ray_angle_rad(optical_u(90.0), intr), ray_angle_rad(optical_u(110.0), intr)
    width = cylinder_diameter_m(0.5 * (right - left), 1.0, 0.0)
    assert float(width) == pytest.approx(20 / 600, rel=2e-4)


def test_tangent_rays_recover_an_off_axis_cylinder_that_a_uniform_scale_stretches():
    intr = Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    diameter, x, z = 0.07, -0.6, 1.0  # a trunk 31 deg left of the optical axis
    rho = math.hypot(x, z)
    alpha, centre = math.asin(diameter / 2 / rho), math.atan2(x, z)
    u_left = intr.cx_px + intr.fx_px * math.tan(centre - alpha)
    u_right = intr.cx_px + intr.fx_px * math.tan(centre + alpha)
    half = 0.5 * (ray_angle_rad(u_right, intr) - ray_angle_rad(u_left, intr))
    surface_range = rho - diameter / 2  # range to the front, with the axis one radius behind it
    assert float(cylinder_diameter_m(half, surface_range, 1.0)) == pytest.approx(diameter, rel=1e-9)
    uniform_scale = (u_right - u_left) * (z - diameter / 2) / intr.fx_px  # the original's m/px idea
    assert uniform_scale > diameter * 1.12


def test_axis_offset_for_the_depth_percentile_of_a_cylinder():
    assert axis_offset_radii_for_percentile(65.0) == pytest.approx(math.sqrt(1 - 0.65**2))
    assert axis_offset_radii_for_percentile(0.0) == 1.0  # the front of the trunk: one radius to the axis
    assert axis_offset_radii_for_percentile(100.0) == 0.0  # its silhouette edge is level with the axis
    # check the closed form on a sampled cylinder: pixels uniform in lateral offset
    r = 0.04
    lateral = np.linspace(-r, r, 200001)
    behind_front = r - np.sqrt(r * r - lateral**2)
    p65 = np.percentile(behind_front, 65.0)
    assert (r - p65) / r == pytest.approx(axis_offset_radii_for_percentile(65.0), abs=1e-3)


def test_camera_point_puts_left_of_centre_at_negative_x():
    x, z = camera_point_m(math.atan2(-0.3, 1.2), math.hypot(0.3, 1.2))
    assert (x, z) == (pytest.approx(-0.3), pytest.approx(1.2))
