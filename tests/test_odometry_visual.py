"""Visual odometry on rendered RGB-D frames with a known camera motion.

The scene (world frame = the first camera's frame: x right, y down, z along the optical axis):
a textured vertical plane at z = 1.5 m and textured vertical cylinders (trunks) in front of
it. Each frame is ray-cast per pixel (inverse mapping through the pinhole model), so colour
and depth agree exactly, as the D435's aligned streams do. The camera faces right of travel,
so driving forward moves the camera centre along world −x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.odometry.increments import visual_increments
from seetree_appliance.odometry.visual import (
    VisualOdometry,
    VoStatus,
    along_track_series,
)
from seetree_appliance.odometry.visual_params import (
    FORWARD_AXIS_IN_CAMERA,
    VisualOdometryParams,
    forward_axis_for_side,
)
from seetree_appliance.perception.width.geometry import D435_COLOUR_848x480, Intrinsics

SMALL = D435_COLOUR_848x480.scaled(0.5)  # 424x240: fast, and the original's working size
BACKDROP_Z_M = 1.5
TEXEL_M = 0.002
TEXTURE_X0_M = -2.5  # texture column 0 in world x; cylinders use columns past the backdrop


@dataclass(frozen=True)
class Cylinder:
    x_m: float
    z_m: float
    radius_m: float


TRUNKS = (Cylinder(-0.35, 1.0, 0.08), Cylinder(0.15, 1.15, 0.06), Cylinder(0.55, 0.9, 0.1))


def texture(seed: int = 7) -> np.ndarray:
    """Grey noise at blob scales of ~1–10 cm (above the pixel footprint, so no aliasing)."""
    rng = np.random.default_rng(seed)
    rows, cols = int(2.0 / TEXEL_M), int(7.0 / TEXEL_M)
    img = np.zeros((rows, cols), np.float32)
    for cell_texels, weight in ((6, 0.5), (18, 1.0), (50, 0.7)):
        small = rng.standard_normal((rows // cell_texels + 2, cols // cell_texels + 2)).astype(np.float32)
        img += weight * cv2.resize(small, (cols, rows), interpolation=cv2.INTER_CUBIC)
    img = (img - img.mean()) / img.std()
    return np.clip(128 + 55 * img, 0, 255).astype(np.float32)


TEXTURE = texture()


def yaw_matrix(yaw_rad: float) -> np.ndarray:
    """Camera-to-world rotation for a turn of the camera about its (vertical) y axis."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def render(centre_m, intr: Intrinsics = SMALL, yaw_rad: float = 0.0, depth_noise_m: float = 0.0,
           rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8, depth uint16 mm) seen by a camera at world point `centre_m` with yaw."""
    u, v = np.meshgrid(np.arange(intr.width_px), np.arange(intr.height_px))
    ray_cam = np.stack([(u - intr.cx_px) / intr.fx_px, (v - intr.cy_px) / intr.fy_px, np.ones(u.shape)], -1)
    ray = ray_cam @ yaw_matrix(yaw_rad).T  # world directions; camera-z component is 1, so s is depth
    cx, cy, cz = centre_m
    s = (BACKDROP_Z_M - cz) / ray[..., 2]
    tex_x = cx + s * ray[..., 0] - TEXTURE_X0_M
    tex_y = cy + s * ray[..., 1] + 1.0
    for i, trunk in enumerate(TRUNKS):
        ox, oz = cx - trunk.x_m, cz - trunk.z_m
        a = ray[..., 0] ** 2 + ray[..., 2] ** 2
        b = 2.0 * (ox * ray[..., 0] + oz * ray[..., 2])
        disc = b * b - 4.0 * a * (ox * ox + oz * oz - trunk.radius_m ** 2)
        hit_s = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
        hit = (disc > 0) & (hit_s > 0) & (hit_s < s)
        px, pz = ox + hit_s * ray[..., 0], oz + hit_s * ray[..., 2]  # relative to the axis
        arc_m = trunk.radius_m * np.arctan2(px, -pz)  # 0 on the side facing the first camera
        s = np.where(hit, hit_s, s)
        tex_x = np.where(hit, 4.5 + 0.7 * i + arc_m, tex_x)
        tex_y = np.where(hit, cy + hit_s * ray[..., 1] + 1.0, tex_y)
    grey = cv2.remap(TEXTURE, (tex_x / TEXEL_M).astype(np.float32), (tex_y / TEXEL_M).astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    rgb = np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    depth_m = s if rng is None else s + rng.normal(0.0, depth_noise_m, s.shape)
    return rgb, np.clip(np.rint(depth_m * 1000.0), 0, 65535).astype(np.uint16)


def forward_centre(distance_m: float, lateral_m: float = 0.0) -> tuple[float, float, float]:
    """Camera centre after driving `distance_m` forward (camera faces right: forward is −x)
    and `lateral_m` towards the row (+z)."""
    return (-distance_m, 0.0, lateral_m)


def params(detector: str = "sift", **overrides) -> VisualOdometryParams:
    return VisualOdometryParams(detector=detector, image_scale=1.0, **overrides)


def pair_step(vo: VisualOdometry, first, second):
    assert vo.step(*first).status is VoStatus.FIRST_FRAME
    return vo.step(*second)


# -- accuracy and sign ---------------------------------------------------------------------


@pytest.mark.parametrize("detector, tolerance_m", [("sift", 0.002), ("orb", 0.002)])
def test_forward_step_is_recovered_within_millimetres(detector, tolerance_m):
    step = pair_step(VisualOdometry(SMALL, params(detector)), render(forward_centre(0.0)),
                     render(forward_centre(0.05)))
    assert step.ok, step.detail
    assert step.along_track_m == pytest.approx(0.05, abs=tolerance_m)
    assert step.inliers >= 50
    assert step.elapsed_ms > 0.0


@pytest.mark.parametrize("detector", ["sift", "orb"])
def test_driving_backward_gives_a_negative_step(detector):
    step = pair_step(VisualOdometry(SMALL, params(detector)), render(forward_centre(0.0)),
                     render(forward_centre(-0.04)))
    assert step.along_track_m == pytest.approx(-0.04, abs=0.003)


def test_forward_axis_follows_from_the_camera_mounting():
    # Vehicle axes (forward, left, up) as unit vectors; build the camera's axes from them.
    forward, left, up = np.eye(3)
    for side, optical in (("right", -left), ("left", left)):
        y_cam = -up  # image rows run downward
        x_cam = np.cross(y_cam, optical)  # right-handed camera: x = y × z
        forward_in_camera = np.array([forward @ x_cam, forward @ y_cam, forward @ optical])
        np.testing.assert_allclose(forward_axis_for_side(side), forward_in_camera, atol=1e-12)
    assert VisualOdometryParams().forward_axis_in_camera == FORWARD_AXIS_IN_CAMERA["right"]


def test_camera_facing_left_reports_forward_as_positive():
    # Facing left of travel, forward is the camera's +x: the centre moves along world +x.
    left = params(forward_axis_in_camera=forward_axis_for_side("left"))
    step = pair_step(VisualOdometry(SMALL, left), render((0.0, 0.0, 0.0)), render((0.03, 0.0, 0.0)))
    assert step.along_track_m == pytest.approx(0.03, abs=0.002)


def test_yaw_between_frames_does_not_leak_lateral_motion_into_the_step():
    yaw_rad, forward_m, lateral_m = math.radians(5.0), 0.04, 0.08
    step = pair_step(VisualOdometry(SMALL, params()), render(forward_centre(0.0)),
                     render(forward_centre(forward_m, lateral_m), yaw_rad=yaw_rad))
    assert step.along_track_m == pytest.approx(forward_m, abs=0.002)
    np.testing.assert_allclose(step.camera_displacement_m, [-forward_m, 0.0, lateral_m], atol=0.003)
    rvec, _ = cv2.Rodrigues(step.rotation)
    assert abs(float(np.linalg.norm(rvec))) == pytest.approx(yaw_rad, abs=math.radians(0.2))
    # The original's output, tvec_x, is off by several mm here: the fix matters.
    assert abs(step.translation_m[0] - forward_m) > 0.004


def test_full_size_frames_with_the_default_half_scale():
    vo = VisualOdometry(D435_COLOUR_848x480)  # defaults: SIFT on half-size images
    step = pair_step(vo, render(forward_centre(0.0), D435_COLOUR_848x480),
                     render(forward_centre(0.03), D435_COLOUR_848x480))
    assert vo.work_intrinsics.width_px == 424
    assert step.along_track_m == pytest.approx(0.03, abs=0.002)


@pytest.mark.parametrize("detector", ["sift", "orb"])
def test_sequence_drift_is_below_two_percent_of_distance(detector):
    rng = np.random.default_rng(3)
    steps_m = np.array([0.03, 0.05, 0.04, 0.06, 0.02, 0.05, 0.04, 0.03])
    travelled_m = np.concatenate([[0.0], np.cumsum(steps_m)])
    vo = VisualOdometry(SMALL, params(detector))
    # Depth noise 2 mm (D435 at 1.5 m): the simulator's noise, not a filter parameter.
    results = [vo.step(*render(forward_centre(d), depth_noise_m=0.002, rng=rng)) for d in travelled_m]
    measured_m = along_track_series(results)
    assert results[0].status is VoStatus.FIRST_FRAME and math.isnan(measured_m[0])
    assert all(r.ok for r in results[1:]), [r.detail for r in results if not r.ok]
    drift_m = abs(np.sum(measured_m[1:]) - travelled_m[-1])
    assert drift_m < 0.02 * travelled_m[-1]
    # Straight into the filter's increments: index 0 becomes 0, the sum is the distance.
    frame_t = np.arange(len(travelled_m)) * 0.1
    inc = visual_increments(frame_t, measured_m, frame_t, np.zeros(len(frame_t)))
    assert inc.distance_m.sum() == pytest.approx(travelled_m[-1], abs=0.02 * travelled_m[-1])


# -- failures: NaN with a reason, never an exception ---------------------------------------


@pytest.mark.parametrize("detector", ["sift", "orb"])
def test_textureless_frame_fails_with_too_few_matches(detector):
    vo = VisualOdometry(SMALL, params(detector))
    vo.step(*render(forward_centre(0.0)))
    _, depth = render(forward_centre(0.02))
    grey = np.full((SMALL.height_px, SMALL.width_px, 3), 128, np.uint8)
    step = vo.step(grey, depth)
    assert math.isnan(step.along_track_m)
    assert step.status is VoStatus.TOO_FEW_MATCHES and not step.ok
    assert "keypoints" in step.detail and step.inliers == 0


def test_zero_depth_fails_with_too_few_depths():
    vo = VisualOdometry(SMALL, params())
    rgb, depth = render(forward_centre(0.0))
    vo.step(rgb, np.zeros_like(depth))  # the previous frame's depth is what PnP needs
    step = vo.step(*render(forward_centre(0.02)))
    assert math.isnan(step.along_track_m)
    assert step.status is VoStatus.TOO_FEW_DEPTHS
    assert step.matches >= 12 and step.valid_depths == 0


def test_jump_above_the_limit_is_implausible():
    step = pair_step(VisualOdometry(SMALL, params(max_step_m=0.02)), render(forward_centre(0.0)),
                     render(forward_centre(0.05)))
    assert step.status is VoStatus.IMPLAUSIBLE_STEP and math.isnan(step.along_track_m)
    assert np.linalg.norm(step.camera_displacement_m) == pytest.approx(0.05, abs=0.003)


def test_frame_of_the_wrong_size_is_reported_and_restarts_tracking():
    vo = VisualOdometry(SMALL, params())
    vo.step(*render(forward_centre(0.0)))
    bad = vo.step(*render(forward_centre(0.02), D435_COLOUR_848x480))
    assert bad.status is VoStatus.BAD_FRAME and "424x240" in bad.detail
    assert vo.step(*render(forward_centre(0.04))).status is VoStatus.FIRST_FRAME
    assert vo.step(*render(forward_centre(0.07))).along_track_m == pytest.approx(0.03, abs=0.002)


def test_tracking_recovers_after_a_failed_frame():
    vo = VisualOdometry(SMALL, params())
    vo.step(*render(forward_centre(0.0)))
    rgb, depth = render(forward_centre(0.02))
    assert vo.step(rgb, np.zeros_like(depth)).ok  # current depth is not used for this step
    assert vo.step(*render(forward_centre(0.04))).status is VoStatus.TOO_FEW_DEPTHS
    assert vo.step(*render(forward_centre(0.07))).along_track_m == pytest.approx(0.03, abs=0.002)


@pytest.mark.parametrize("key, value", [("detector", "surf"), ("ratio_test", 1.5), ("depth_median_px", 7),
                                        ("forward_axis_in_camera", (1.0, 1.0, 0.0)), ("min_inliers", 2)])
def test_bad_parameters_name_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        VisualOdometryParams(**{key: value})


def test_flann_matching_gives_the_same_step_as_brute_force():
    first, second = render(forward_centre(0.0)), render(forward_centre(0.05))
    brute = pair_step(VisualOdometry(SMALL, params()), first, second)
    flann = pair_step(VisualOdometry(SMALL, params(sift_matcher="flann")), first, second)
    assert flann.ok and flann.inliers >= 0.8 * brute.inliers
    assert flann.along_track_m == pytest.approx(brute.along_track_m, abs=0.0005)


def test_points_on_trunk_silhouettes_get_no_depth():
    vo = VisualOdometry(SMALL, params())
    rgb, depth = render(forward_centre(0.0))
    prepared = vo._prepare(rgb, depth)
    row = int(SMALL.cy_px)
    edge_col = int(np.argmax(depth[row] < 1200))  # first trunk column from the left (TRUNKS[0])
    assert depth[row, edge_col - 1] > 1400  # the backdrop just left of it: a 0.5 m step
    half_window_px = VisualOdometryParams().depth_edge_px // 2
    assert np.all(prepared.depth_m[row, edge_col - half_window_px:edge_col + half_window_px] == 0.0)
    assert prepared.depth_m[row, edge_col - 20] == pytest.approx(1.5, abs=0.002)
    assert prepared.depth_m[row, edge_col + 20] == pytest.approx(depth[row, edge_col + 20] / 1000, abs=0.002)


def test_non_arrays_are_a_bad_frame_and_views_are_accepted():
    vo = VisualOdometry(SMALL, params())
    assert vo.step(None, None).status is VoStatus.BAD_FRAME
    rgb, depth = render(forward_centre(0.0))
    vo.step(rgb[..., ::-1], depth)  # a BGR view: not contiguous in memory
    rgb, depth = render(forward_centre(0.02))
    assert vo.step(rgb[..., ::-1], depth).along_track_m == pytest.approx(0.02, abs=0.002)
