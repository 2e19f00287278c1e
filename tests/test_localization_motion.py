"""Motion models: the filter's prediction step fed by each odometry source, against truth."""

import math

import numpy as np
import pytest

from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import (
    DEFAULT_MOTION_NOISE,
    FilterParams,
    MotionNoise,
    StartArea,
)
from seetree_appliance.odometry import increments as odo

ZERO_NOISE = MotionNoise(0.0, 0.0, 0.0, 0.0, 0.0)


def _arc_truth(duration_s=20.0, rate_hz=100.0, v=0.4, yaw_rate=0.08, heading0=0.3):
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    th = heading0 + yaw_rate * t
    radius = v / yaw_rate
    x = radius * (np.sin(th) - math.sin(heading0))
    y = -radius * (np.cos(th) - math.cos(heading0))
    return t, x, y, th, np.full_like(t, v), np.full_like(t, yaw_rate)


def _single_particle_filter(block_map, x0, y0, th0):
    pf = ParticleFilter(block_map, FilterParams(min_clearance_m=0.0), np.random.default_rng(0))
    pf.initialize(StartArea(x0, y0, 1e-9, 1e-9, 0.0, th0, 0.0, both_directions=False), n_particles=1)
    return pf


def _drive(pf, inc):
    for k in range(1, len(inc)):
        pf.predict(inc.distance_m[k], inc.dheading_rad[k], inc.t_s[k] - inc.t_s[k - 1], noise=ZERO_NOISE)
    return pf.x[0], pf.y[0], pf.th[0]


@pytest.mark.parametrize("source", ["wheel", "wheel_imu", "gnss", "gnss_velocity", "visual"])
def test_each_motion_model_follows_ground_truth_arc(block_map, source):
    t, x, y, th, v, w = _arc_truth()
    frame_t = np.arange(0.0, t[-1] + 1e-9, 0.1)
    if source == "wheel":
        inc = odo.wheel_increments(frame_t, t, v, w)
    elif source == "wheel_imu":
        inc = odo.wheel_imu_increments(frame_t, t, v, t, odo.wrap_angle(th))
    elif source == "gnss":
        gt = t[::10]
        inc = odo.gnss_increments(frame_t, gt, x[::10], y[::10], t, odo.wrap_angle(th))
    elif source == "gnss_velocity":  # the receiver's velocity at 10 Hz, held between epochs
        gt = t[::10]
        inc = odo.gnss_increments(frame_t, gt, None, None, t, odo.wrap_angle(th),
                                  (v * np.cos(th))[::10], (v * np.sin(th))[::10])
    else:
        vo = np.concatenate([[np.nan], np.full(len(frame_t) - 1, 0.4 * 0.1)])
        inc = odo.visual_increments(frame_t, vo, t, odo.wrap_angle(th))
    pf = _single_particle_filter(block_map, x[0] + 200.0, y[0] + 200.0, th[0])
    px, py, pth = _drive(pf, inc)
    err = math.hypot(px - 200.0 - x[-1], py - 200.0 - y[-1])
    # 8 m of arc: the GNSS projection keeps only the along-heading part of each chord.
    assert err < (0.02 if source.startswith("gnss") else 0.005), err
    assert abs(odo.wrap_angle(pth - th[-1])) < 1e-3


def test_gnss_velocity_odometry_ignores_the_fixes_offset_and_is_held_at_most_half_a_second():
    frame_t = np.arange(0.0, 10.0 + 1e-9, 0.1)
    gt = np.arange(0.0, 10.0 + 1e-9, 0.1)
    heading = np.zeros_like(gt)
    offset = 0.05 * gt  # the fixes walk away at 5 cm/s (a drifting offset); the velocity does not
    fixes = odo.gnss_increments(frame_t, gt, 0.4 * gt + offset, 0 * gt, gt, heading)
    vel = odo.gnss_increments(frame_t, gt, 0.4 * gt + offset, 0 * gt, gt, heading,
                              np.full_like(gt, 0.4), np.zeros_like(gt))
    assert fixes.distance_m.sum() == pytest.approx(4.5, abs=1e-9)
    assert vel.distance_m.sum() == pytest.approx(4.0, abs=1e-9)
    blend = odo.gnss_increments(frame_t, gt, 0.4 * gt + offset, 0 * gt, gt, heading,
                                np.full_like(gt, 0.4), np.zeros_like(gt), odo.gnss_fix_weight("blend"))
    assert blend.distance_m.sum() == pytest.approx(4.5 / 3 + 4.0 * 2 / 3, abs=1e-9)
    # A receiver that stops at 2 s: its last velocity carries 0.5 s, then nothing moves.
    stop = gt <= 2.0
    held = odo.gnss_increments(frame_t, gt[stop], None, None, gt, heading,
                               np.full(stop.sum(), 0.4), np.zeros(stop.sum()))
    assert held.distance_m.sum() == pytest.approx(0.4 * 2.5, abs=1e-9)
    assert np.all(held.distance_m[frame_t > 2.5 + 1e-9] == 0.0)


def test_speed_and_course_become_a_map_velocity_with_the_grid_convergence():
    vx, vy = odo.velocity_from_speed_course([1.0, 2.0], [0.0, 90.0], 0.0)
    assert np.allclose(vx, [0.0, 2.0], atol=1e-12) and np.allclose(vy, [1.0, 0.0], atol=1e-12)
    # Convergence -2 deg: true north lies 2 deg clockwise of grid north (as east of a UTM zone's
    # central meridian), so driving due north moves a little grid-east: map heading 88 deg.
    vx, vy = odo.velocity_from_speed_course(1.0, 0.0, math.radians(-2.0))
    assert math.degrees(math.atan2(vy, vx)) == pytest.approx(88.0, abs=1e-9)
    assert vx == pytest.approx(math.sin(math.radians(2.0)), abs=1e-12)


def test_plain_wheel_odometry_drifts_when_its_yaw_rate_is_biased(block_map):
    t, x, y, th, v, w = _arc_truth()
    frame_t = np.arange(0.0, t[-1] + 1e-9, 0.1)
    biased = odo.wheel_increments(frame_t, t, v, w + 0.01)
    fused = odo.wheel_imu_increments(frame_t, t, v, t, odo.wrap_angle(th))
    assert abs(biased.dheading_rad.sum() - (th[-1] - th[0])) == pytest.approx(0.2, abs=1e-3)
    assert abs(fused.dheading_rad.sum() - (th[-1] - th[0])) < 1e-6


def test_motion_noise_spread_matches_its_model(block_map):
    noise = MotionNoise(distance_sd_frac=0.1, distance_sd_m_per_sqrt_s=0.0, heading_sd_frac=0.0,
                        heading_sd_rad_per_m=0.05, heading_sd_rad_per_sqrt_s=0.0)
    pf = ParticleFilter(block_map, FilterParams(min_clearance_m=0.0), np.random.default_rng(3))
    pf.initialize(StartArea(300.0, 300.0, 1e-9, 1e-9, 0.0, 0.0, 0.0, both_directions=False), n_particles=20000)
    pf.predict(1.0, 0.0, 1.0, noise=noise)
    assert np.std(pf.x - 300.0) == pytest.approx(0.1, rel=0.05)
    assert np.std(pf.th) == pytest.approx(0.05, rel=0.05)
    assert np.mean(pf.x - 300.0) == pytest.approx(1.0, abs=0.005)
    # cos/sin carried with each particle stay consistent with its heading.
    assert np.allclose(pf.cos_th, np.cos(pf.th), atol=1e-6)
    assert np.allclose(pf.sin_th, np.sin(pf.th), atol=1e-6)


def test_headings_diffuse_at_the_tracking_rate_once_converged(block_map):
    noise = MotionNoise(distance_sd_frac=0.0, distance_sd_m_per_sqrt_s=0.0, heading_sd_frac=0.0,
                        heading_sd_rad_per_m=0.08, heading_sd_rad_per_sqrt_s=0.02,
                        tracking_heading_sd_rad_per_m=0.03, tracking_heading_sd_rad_per_sqrt_s=0.01)
    pf = ParticleFilter(block_map, FilterParams(min_clearance_m=0.0), np.random.default_rng(4))
    area = StartArea(300.0, 300.0, 1e-9, 1e-9, 0.0, 0.0, 0.0, both_directions=False)
    none = (np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool))
    spreads, tracking = [], []
    for converge_first in (False, True, False):
        pf.initialize(area, n_particles=20000)  # a new search each time
        if converge_first:
            assert pf.update(*none)  # one point: converged at once
        tracking.append(pf.tracking)
        pf.predict(1.0, 0.0, 1.0, noise=noise)
        spreads.append(float(np.std(pf.th)))
    assert tracking == [False, True, False]  # initialize() starts a new search
    # searching: 0.08 per metre + 0.02 per sqrt(s); tracking: 0.03 + 0.01
    assert spreads[0] == pytest.approx(0.10, rel=0.05) and spreads[2] == pytest.approx(0.10, rel=0.05)
    assert spreads[1] == pytest.approx(0.04, rel=0.05)
    # Unset tracking terms keep the searching ones.
    pf.initialize(area, n_particles=20000)
    assert pf.update(*none)
    pf.predict(1.0, 0.0, 1.0, noise=MotionNoise(distance_sd_frac=0.0, distance_sd_m_per_sqrt_s=0.0,
                                                heading_sd_frac=0.0, heading_sd_rad_per_m=0.08,
                                                heading_sd_rad_per_sqrt_s=0.02))
    assert float(np.std(pf.th)) == pytest.approx(0.10, rel=0.05)


def test_the_imu_heading_modes_track_with_less_heading_diffusion_than_they_search():
    for source in ("wheel_imu", "gnss"):
        m = DEFAULT_MOTION_NOISE[source]
        assert m.tracking_heading_sd_rad_per_m < m.heading_sd_rad_per_m
        assert m.tracking_heading_sd_rad_per_sqrt_s < m.heading_sd_rad_per_sqrt_s


def test_visual_odometry_failure_is_bridged_not_dropped():
    frame_t = np.arange(0.0, 1.0, 0.1)
    vo = np.full(len(frame_t), 0.04)
    vo[5] = np.nan
    inc = odo.visual_increments(frame_t, vo, frame_t, np.zeros(len(frame_t)))
    assert inc.distance_m[5] == pytest.approx(0.04)
    assert inc.noise_scale[5] > 1.0 and inc.noise_scale[4] == 1.0


def test_initialization_fills_rotated_rectangle_clear_of_trees(block_map):
    pf = ParticleFilter(block_map, FilterParams(), np.random.default_rng(1))
    h = math.radians(58)
    cx, cy = block_map.xy_m.mean(axis=0)
    pf.initialize(StartArea(cx, cy, 10.0, 20.0, h, h, math.radians(10), True), n_particles=20001)
    assert pf.n_particles == 20001
    c, s = math.cos(-h), math.sin(-h)
    u = c * (pf.x - cx) - s * (pf.y - cy)
    v = s * (pf.x - cx) + c * (pf.y - cy)
    assert np.all(np.abs(u) <= 5.0 + 1e-9) and np.all(np.abs(v) <= 10.0 + 1e-9)
    d = np.min(np.hypot(pf.x[:, None] - block_map.xy_m[None, :, 0],
                        pf.y[:, None] - block_map.xy_m[None, :, 1]), axis=1)
    assert d.min() >= 0.8 - 0.08  # grid lookup is exact to within one 0.1 m cell diagonal/2
    dh = np.abs(odo.wrap_angle(pf.th - h))
    forward = dh < math.radians(5.01)
    backward = np.abs(odo.wrap_angle(pf.th - h - math.pi)) < math.radians(5.01)
    assert np.all(forward | backward)
    assert abs(int(forward.sum()) - int(backward.sum())) <= 1
