"""Live odometry increments equal the recorded-array ones (odometry/increments.py) on a simulated drive."""

from __future__ import annotations

import numpy as np
import pytest

from seetree_appliance.evaluation.simulated import rundata_from_sim
from seetree_appliance.runtime.live_odometry import LiveOdometry
from seetree_appliance.sim.blocks import block_map
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.trajectory import standard_turns
from seetree_appliance.sim.world import World


@pytest.fixture(scope="module")
def drive():
    world = World.from_map(block_map(n_rows=4, trees_per_row=30), SimConfig.default(), np.random.default_rng(1))
    traj = standard_turns(world, 1, np.random.default_rng(2))[0]  # a headland turn: heading changes a lot
    sim = simulate_run(world, traj, world.config, np.random.default_rng(3))
    return sim, {m: rundata_from_sim(sim, "turn", gnss_method=m) for m in ("velocity", "fixes", "blend")}


def _live(sim, gnss_velocity: bool = True, gnss_method: str = "velocity") -> LiveOdometry:
    odo = LiveOdometry(history_s=1e9, gnss_method=gnss_method)
    events = ([(t, "w", i) for i, t in enumerate(sim.wheel.t_s)] + [(t, "i", i) for i, t in enumerate(sim.imu.t_s)]
              + [(t, "g", i) for i, t in enumerate(sim.gnss.t_s)])
    for t, kind, i in sorted(events):
        if kind == "w":
            odo.add_wheel(t, sim.wheel.v_mps[i], sim.wheel.yaw_rate_rps[i])
        elif kind == "i":
            odo.add_imu(t, sim.imu.yaw_rad[i])
        else:
            v = sim.gnss.velocity_xy_mps[i] if gnss_velocity else (None, None)
            odo.add_gnss(t, sim.gnss.x_m[i], sim.gnss.y_m[i], *v)
    return odo


@pytest.mark.parametrize("source", ["wheel", "wheel_imu", "gnss", "gnss_fixes", "gnss_blend"])
def test_live_increments_match_the_recorded_ones(drive, source):
    sim, runs = drive
    method = {"gnss_fixes": "fixes", "gnss_blend": "blend"}.get(source, "velocity")
    odo = _live(sim, gnss_velocity=method != "fixes", gnss_method="blend" if method == "blend" else "velocity")
    run = runs[method]
    t = run.frame_t_s
    source = "gnss" if source.startswith("gnss") else source
    ref = run.increments[source]
    k = np.arange(5, len(t), 7)
    got = [odo.increment(source, t[i - 1], t[i]) for i in k]
    assert all(g is not None for g in got)
    assert np.allclose([g.distance_m for g in got], ref.distance_m[k], atol=1e-9)
    assert np.allclose([g.dheading_rad for g in got], ref.dheading_rad[k], atol=1e-9)


def test_visual_steps_are_used_and_failures_bridged():
    odo = LiveOdometry()
    for t in np.arange(0, 2.01, 0.01):
        odo.add_imu(t, 0.1 * t)
    odo.add_vo(0.1, 0.04)
    odo.add_vo(0.2, float("nan"))
    a = odo.increment("visual", 0.0, 0.1)
    b = odo.increment("visual", 0.1, 0.2)
    assert a.distance_m == pytest.approx(0.04) and a.noise_scale == 1.0
    assert b.distance_m == pytest.approx(0.04) and b.noise_scale == 3.0  # bridged at the last speed
    assert b.dheading_rad == pytest.approx(0.01)


def test_no_samples_means_no_increment():
    odo = LiveOdometry()
    assert odo.increment("wheel_imu", 0.0, 0.1) is None
    assert odo.imu_heading_at(0.0) is None
    with pytest.raises(ValueError):
        odo.increment("teleport", 0.0, 1.0)


def test_causal_heading_increments_add_up_through_a_turn():
    """The owner gives a frame's step only the samples received up to the frame, so the newest
    IMU sample is up to 10 ms older than the frame. Heading increments must still add up to the
    turn: a 0.3 rad/s turn over 20 s at 15 fps, frames between the 100 Hz IMU samples."""
    odo = LiveOdometry()
    rate_rps = 0.3
    imu_t = np.arange(0.0, 21.0, 0.01)
    frames = 0.0037 + np.arange(1, 300) / 15.0
    given = 0
    total = 0.0
    for t0, t1 in zip(frames[:-1], frames[1:]):
        while given < imu_t.size and imu_t[given] <= t1:
            odo.add_imu(float(imu_t[given]), float(np.angle(np.exp(1j * rate_rps * imu_t[given]))))
            odo.add_wheel(float(imu_t[given]), 1.0, rate_rps)
            given += 1
        inc = odo.increment("wheel_imu", float(t0), float(t1))
        total += inc.dheading_rad
    expected = rate_rps * (frames[-1] - frames[0])
    assert total == pytest.approx(expected, abs=2e-3)  # it lost ~0.4 rad when each end was clamped
    assert odo.imu_heading_at(float(frames[-1])) == pytest.approx(np.angle(np.exp(1j * rate_rps * frames[-1])),
                                                                  abs=1e-3)


def test_an_imu_that_stops_does_not_carry_its_noise_into_the_heading():
    """A still vehicle, yaw noise of ~0.5 degree, receipt jitter, and the last two reports 2 ms
    apart (read in one go): past the newest report the yaw is carried at the newest samples'
    least-squares rate, for at most EXTRAPOLATE_S. The last two samples' own slope (0.2 degree in
    2 ms: 100 deg/s) once turned the particles by 9 degrees a frame after an unplug."""
    from seetree_appliance.runtime.live_odometry import EXTRAPOLATE_S

    rng = np.random.default_rng(4)
    odo = LiveOdometry()
    t = np.arange(0.0, 1.0, 0.01) + rng.uniform(0.0, 0.004, 100)
    yaw = np.radians(60.0 + rng.normal(0.0, 0.5, 100))
    t = np.append(t, t[-1] + 0.002)
    yaw = np.append(yaw, yaw[-1] + np.radians(0.2))
    for ti, yi in zip(t, yaw):
        odo.add_imu(float(ti), float(yi))
    # 3 sigma of a least-squares slope of 11 samples (0.5 deg) over 0.1 s, times EXTRAPOLATE_S:
    # 0.47 deg. The two-sample slope gives 3 degrees at 0.03 s, and gave 10 at its old 0.1 s cap.
    for gap_s in (0.005, EXTRAPOLATE_S, 0.3):  # the IMU stopped: frames keep coming
        carried = odo.imu_heading_at(float(t[-1] + gap_s)) - yaw[-1]
        assert abs(np.degrees(carried)) < 0.5, (gap_s, np.degrees(carried))


def test_gnss_uses_the_receivers_velocity_only_where_every_epoch_has_one():
    odo = LiveOdometry(gnss_method="velocity")
    for t in np.arange(0, 3.01, 0.01):
        odo.add_imu(t, 0.0)
    for k, t in enumerate(np.arange(0.0, 3.01, 0.1)):
        # fixes drift 0.1 m/s faster than the receiver's velocity says; epoch 15 has no speed/course
        v = (None, None) if k == 15 else (0.4, 0.0)
        odo.add_gnss(t, 0.5 * t, 0.0, *v)
    assert odo.increment("gnss", 0.2, 1.2).distance_m == pytest.approx(0.4, abs=1e-9)
    assert odo.increment("gnss", 1.2, 1.7).distance_m == pytest.approx(0.25, abs=1e-9)  # fixes across epoch 15
    assert odo.increment("gnss", 1.7, 2.2).distance_m == pytest.approx(0.2, abs=1e-9)
    # the receiver stops reporting after 3.0 s: its velocity is carried 0.5 s, then nothing moves
    assert odo.increment("gnss", 2.95, 4.0).distance_m == pytest.approx(0.4 * 0.55, abs=1e-9)


def test_the_gnss_blend_mixes_a_third_of_the_fixes_into_the_velocity():
    odo = LiveOdometry(gnss_method="blend")
    for t in np.arange(0, 3.01, 0.01):
        odo.add_imu(t, 0.0)
    for t in np.arange(0.0, 3.01, 0.1):
        odo.add_gnss(t, 0.5 * t, 0.0, 0.4, 0.0)  # fixes 0.5 m/s, velocity 0.4 m/s
    # between frames at 0.25 and 1.25 s: the fixes of 0.2 and 1.2 s moved 0.5 m, the velocity 0.4 m
    assert odo.increment("gnss", 0.25, 1.25).distance_m == pytest.approx(0.5 / 3 + 0.4 * 2 / 3, abs=1e-9)
    with pytest.raises(ValueError, match="unknown GNSS odometry method 'doppler'"):
        LiveOdometry(gnss_method="doppler")
