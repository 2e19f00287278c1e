"""Motion sensor models: wheel drift in turns, IMU orientation, GNSS drift, visual odometry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from seetree_appliance.sim.blocks import block_map
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.diagnostics import drift_over, drift_summary
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.sensors import ou_process, simulate_wheel
from seetree_appliance.sim.trajectory import row_traversal, standard_turns, wrap_angle
from seetree_appliance.sim.world import World


@pytest.fixture(scope="module")
def world():
    return World.from_map(block_map(n_rows=8, trees_per_row=95), SimConfig.default(), np.random.default_rng(1))


@pytest.fixture(scope="module")
def run(world):
    traj = row_traversal(world, 4, 1, np.random.default_rng(2))
    return simulate_run(world, traj, world.config, np.random.default_rng(3))


def test_sensor_rates_and_clock(run):
    d = run.truth.duration_s
    assert d > 240
    for stream, hz in ((run.wheel, 50), (run.imu, 100), (run.gnss, 10), (run.frames, 10)):
        assert np.allclose(np.diff(stream.t_s), 1 / hz) and stream.t_s[0] == 0.0 and stream.t_s[-1] <= d


def test_plain_wheel_heading_drifts_over_a_turn_much_more_than_the_imu(world):
    """The reason plain wheel odometry lost turns in the paper (0.786 vs 0.974 with the IMU)."""
    turns = standard_turns(world, 20, np.random.default_rng(4))
    s = drift_summary(drift_over(world, turns, world.config, np.random.default_rng(5)))
    wheel, imu = s["heading_error_wheel_deg"]["mean_abs"], s["heading_error_imu_deg"]["mean_abs"]
    assert 3.0 < wheel < 12.0                  # a few degrees over a 180-degree turn
    assert imu < 1.2 and wheel > 4 * imu
    assert s["position_error_wheel_m"]["mean"] > 0.5 > 3 * s["position_error_wheel_imu_m"]["mean"]


def test_wheel_yaw_scale_error_is_worse_in_turns(world):
    cfg = dataclasses.replace(world.config.wheel, yaw_rate_noise_sd_rps=0.0, yaw_rate_bias_sd_rps=0.0,
                              yaw_rate_scale_error_sd_frac=0.0, skid_yaw_rate_scale_error_sd_frac=0.0)
    tr = standard_turns(world, 1, np.random.default_rng(6))[0]
    wh = simulate_wheel(tr, cfg, np.random.default_rng(7))
    truth = tr.sample(wh.t_s)["yaw_rate_rps"]
    turning = np.abs(truth) > 0.2
    ratio = wh.yaw_rate_rps[turning] / truth[turning]
    assert np.allclose(ratio, 1.0 + cfg.skid_yaw_rate_scale_error_mean_frac)


def test_wheel_slip_bursts_over_report_speed(world, run):
    cfg = dataclasses.replace(world.config.wheel, slip_rate_per_s=0.05, speed_noise_sd_mps=0.0,
                              speed_scale_error_sd_frac=0.0)
    wh = simulate_wheel(run.truth, cfg, np.random.default_rng(8))
    truth = run.truth.sample(wh.t_s)["v_mps"]
    assert 0.02 < wh.slipping.mean() < 0.3
    assert np.allclose(wh.v_mps[wh.slipping] / truth[wh.slipping], 1 + cfg.slip_speed_excess_frac)
    assert np.allclose(wh.v_mps[~wh.slipping], truth[~wh.slipping])


def test_imu_yaw_is_truth_plus_constant_bias_slow_drift_and_white_noise(run):
    imu = run.imu
    truth = run.truth.sample(imu.t_s)["heading_rad"]
    err = wrap_angle(imu.yaw_rad - truth)
    assert np.all(imu.yaw_rad >= -np.pi) and np.all(imu.yaw_rad < np.pi)
    assert np.mean(err) == pytest.approx(imu.yaw_bias_rad, abs=np.radians(1.0))
    white = np.diff(err) / np.sqrt(2)
    assert np.degrees(white.std()) == pytest.approx(0.5, rel=0.1)
    assert np.all(imu.accuracy_rad > np.radians(2.0)) and np.all(np.diff(imu.accuracy_rad) >= 0)


def test_gnss_offset_is_tenths_of_a_metre_and_changes_over_minutes(world):
    errs = []
    for seed in range(6):
        tr = row_traversal(world, 2 + seed % 4, 1 if seed % 2 else -1, np.random.default_rng(10 + seed))
        g = simulate_run(world, tr, world.config, np.random.default_rng(20 + seed)).gnss
        errs.append(np.column_stack([g.x_m, g.y_m]) - g.antenna_xy_m)
        assert np.diff(errs[-1], axis=0).std() < 0.05          # fix-to-fix jitter ~ 2 cm * sqrt(2)
        x, y = world.frame.to_xy(g.lon_deg, g.lat_deg)
        assert np.allclose(x, g.x_m, atol=1e-6) and np.allclose(y, g.y_m, atol=1e-6)
        assert np.all(g.fix_quality == 1) and np.all(g.satellites > 4) and np.all(g.hdop > 0)
    e = np.concatenate(errs)
    assert 0.2 < e.std() < 0.7                                 # per axis: tenths of a metre
    assert 0.2 < np.hypot(e[:, 0], e[:, 1]).mean() < 0.9

    def autocorr(lag_s):                                       # pooled over runs, zero-mean process
        lag = int(lag_s * 10)
        num = sum(np.sum(x[:-lag] * x[lag:]) for x in errs)
        return num / sum(np.sum(x[:-lag] ** 2) for x in errs)
    assert autocorr(1) > 0.95 and autocorr(10) > 0.8           # slow: the offset changes over minutes
    assert autocorr(100) < autocorr(10) - 0.2
    rate = np.concatenate([np.abs(np.diff(x[::10], axis=0)) for x in errs])   # change per second
    assert np.median(rate) < 0.05


def test_gnss_velocity_is_the_antennas_plus_its_own_noise_and_leaves_the_fixes_alone(world):
    antenna = dataclasses.replace(world.config.gnss, antenna_x_m=0.8, antenna_y_m=0.3)
    cfg = dataclasses.replace(world.config, gnss=antenna)
    tr = standard_turns(world, 1, np.random.default_rng(5))[0]  # a turn: the lever arm sweeps
    g = simulate_run(world, tr, cfg, np.random.default_rng(6)).gnss
    # The truth velocity is the derivative of the true antenna positions, lever arm included.
    fd = np.gradient(g.antenna_xy_m, g.t_s, axis=0)[2:-2]
    assert np.abs(fd - g.antenna_velocity_xy_mps[2:-2]).max() < 0.005
    truth = tr.sample(g.t_s)
    vehicle = truth["v_mps"][:, None] * np.column_stack([np.cos(truth["heading_rad"]), np.sin(truth["heading_rad"])])
    assert np.hypot(*(g.antenna_velocity_xy_mps - vehicle).T).max() > 0.05  # the sweep is really there
    err = g.velocity_xy_mps - g.antenna_velocity_xy_mps
    expected_sd = np.hypot(antenna.velocity_noise_sd_mps, antenna.velocity_bias_sd_mps)
    assert err.std(axis=0) == pytest.approx([expected_sd] * 2, rel=0.15)
    # White noise dominates epoch to epoch; the slow term is what survives averaging.
    assert np.abs(err.mean(axis=0)).max() < 5 * antenna.velocity_bias_sd_mps
    # Velocity draws come from their own stream: the fixes do not depend on them.
    quiet = dataclasses.replace(cfg, gnss=dataclasses.replace(antenna, velocity_noise_sd_mps=0.0,
                                                               velocity_bias_sd_mps=0.0))
    g0 = simulate_run(world, tr, quiet, np.random.default_rng(6)).gnss
    assert np.array_equal(g0.x_m, g.x_m) and np.array_equal(g0.y_m, g.y_m)
    assert np.allclose(g0.velocity_xy_mps, g.antenna_velocity_xy_mps, atol=1e-12)


def test_ou_process_has_the_stationary_sd_and_time_constant():
    t = np.arange(0, 200000, 1.0)
    x = ou_process(t, 0.4, 120.0, np.random.default_rng(0), dims=1)[:, 0]
    assert x.std() == pytest.approx(0.4, rel=0.1)
    assert np.corrcoef(x[:-120], x[120:])[0, 1] == pytest.approx(np.exp(-1), abs=0.05)


def test_visual_odometry_measures_forward_displacement_with_failures(run):
    f = run.frames
    assert np.isnan(f.vo_forward_m[0])
    ok = ~np.isnan(f.vo_forward_m)
    fail = 1 - ok[1:].mean()
    assert 0.005 < fail < 0.06
    assert np.median(f.vo_true_forward_m[1:]) == pytest.approx(0.04, rel=0.1)   # 0.4 m/s at 10 fps
    rel = f.vo_forward_m[ok] / f.vo_true_forward_m[ok]
    assert np.median(rel) == pytest.approx(1.0, abs=0.03) and 0.02 < np.std(rel) < 0.15
    total = np.nansum(f.vo_forward_m) / (1 - fail)
    assert total == pytest.approx(run.truth.length_m, rel=0.05)
