"""GNSS health: jumps, drift, frozen/stale fixes, garbage and an unplugged receiver are caught,
and the odometry source drops to wheel + IMU (and further) without losing localization."""

import math

import numpy as np
import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.evaluation.simulated import rundata_from_sim
from seetree_appliance.evaluation.trials import USES_IMU
from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import DEFAULT_MOTION_NOISE, FilterParams, StartArea
from seetree_appliance.odometry import increments as odo
from seetree_appliance.orchard.frames import MapFrame
from seetree_appliance.runtime.gnss_health import (OK, RECOVERING, GnssHealth, GnssHealthSettings,
                                                   OdometrySelector)
from seetree_appliance.sensors.samples import GnssFix
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.trajectory import row_traversal
from seetree_appliance.sim.world import World

from conftest import make_block_map

FRAME = MapFrame.local_tangent_plane(-119.68, 46.28)


def _fix(t, x, y, *, quality=1, hdop=0.9, sats=14, device_time="t", lat=None, lon=None):
    if lat is None and lon is None:
        lo, la = FRAME.to_lonlat(x, y)
        lat, lon = float(la), float(lo)
    return GnssFix(t, t if device_time == "t" else device_time, lat, lon, None, quality, sats, hdop, None, None)


def _drive(health, t0, t1, speed=0.5, heading=0.0, fix_hz=5.0, fix=None, wheel_hz=50.0, x0=0.0):
    """Feed wheel motion at 50 Hz and fixes at 5 Hz for a straight drive; returns the verdicts.
    `fix(t, x, y)` makes each fix (default: the true position)."""
    verdicts = []
    n_w = int(round((t1 - t0) * wheel_hz))
    next_fix = t0
    for i in range(1, n_w + 1):
        t = t0 + i / wheel_hz
        health.on_motion(t, speed / wheel_hz, heading)
        if t >= next_fix - 1e-9:
            x = x0 + speed * (t - t0) * math.cos(heading)
            y = speed * (t - t0) * math.sin(heading)
            verdicts.append(health.on_fix((fix or _fix)(t, x, y)))
            next_fix += 1.0 / fix_hz
    return verdicts


def test_clean_fixes_are_ok_and_gnss_is_used_after_the_startup_wait():
    h = GnssHealth(FRAME)
    sel = OdometrySelector(h)
    vs = _drive(h, 0.0, 1.0)
    assert all(v.problem is None for v in vs)
    d = sel.select(1.0)
    assert d.source == "wheel_imu" and d.gnss_state == RECOVERING and "clean for" in d.reason
    _drive(h, 1.0, 3.0, x0=0.5)
    d = sel.select(3.0)
    assert d.source == "gnss" and d.changed and d.gnss_state == OK


def test_frozen_fixes_while_the_wheels_move_are_flagged_but_not_while_standing():
    h = GnssHealth(FRAME)
    _drive(h, 0.0, 3.0)
    frozen = _drive(h, 3.0, 6.0, fix=lambda t, x, y: _fix(t, 1.5, 0.0), x0=1.5)
    problems = [v.problem for v in frozen]
    # 0.5 m/s: the wheels have gone frozen_min_motion_m (0.2 m) after 0.4 s of identical fixes.
    first = problems.index("frozen")
    assert 1 <= first <= 3, problems
    assert h.state == "frozen" and "unchanged" in h.detail
    still = GnssHealth(FRAME)
    vs = _drive(still, 0.0, 5.0, speed=0.0)
    assert all(v.problem is None for v in vs)


def test_frozen_since_long_before_the_vehicle_moves_off():
    h = GnssHealth(FRAME)
    _drive(h, 0.0, 60.0, speed=0.0)  # a minute standing: identical fixes are fine
    vs = _drive(h, 60.0, 63.0, fix=lambda t, x, y: _fix(t, 0.0, 0.0))
    assert "frozen" in [v.problem for v in vs]


def test_fields_of_the_wrong_type_are_garbage():
    h = GnssHealth(FRAME)
    _drive(h, 0.0, 1.0)
    v = h.on_fix(GnssFix(1.1, 1.1, 46.28, -119.68, None, 1, 12, "bad", None, None))
    assert v.problem == "garbage"
    assert h.on_fix(GnssFix(1.2, 1.2, 46.28, -119.68, None, "x", 12, 0.9, None, None)).problem == "garbage"


def test_a_repeated_device_time_is_stale():
    h = GnssHealth(FRAME)
    _drive(h, 0.0, 2.0)
    v = h.on_fix(_fix(2.1, 1.0, 0.0, device_time=2.0))  # the 2.0 s sentence again
    assert v.problem == "stale"
    assert h.on_fix(_fix(2.2, 1.1, 0.0)).problem is None


@pytest.mark.parametrize("lat,lon,quality,problem", [
    (None, None, 1, "garbage"),
    (float("nan"), -119.68, 1, "garbage"),
    (999.0, -119.68, 1, "garbage"),
    ("46.28", None, 1, "garbage"),
    (46.28, -119.68, 0, "no_fix"),
])
def test_garbage_and_no_fix_are_handled(lat, lon, quality, problem):
    h = GnssHealth(FRAME)
    sel = OdometrySelector(h)
    _drive(h, 0.0, 3.0)
    assert sel.select(3.0).source == "gnss"
    v = h.on_fix(GnssFix(3.1, 3.1, lat, lon, None, quality, 0, None, None, None))
    assert v.problem == problem
    d = sel.select(3.1)
    assert d.source == "wheel_imu" and d.changed and problem in d.reason


def test_a_jump_behind_a_gap_of_garbage_is_still_a_jump():
    h = GnssHealth(FRAME)
    _drive(h, 0.0, 3.0)
    h.on_fix(GnssFix(3.1, 3.1, None, None, None, 1, 0, None, None, None))
    v = h.on_fix(_fix(3.2, 1.6 + 20.0, 0.0))
    assert v.problem == "jump" and v.residual_m > 19.0


def test_poor_hdop_and_few_satellites():
    h = GnssHealth(FRAME)
    _drive(h, 0.0, 1.0)
    assert h.on_fix(_fix(1.1, 0.55, 0.0, hdop=9.0)).problem == "poor"
    assert h.on_fix(_fix(1.2, 0.6, 0.0, sats=2)).problem == "poor"
    assert h.on_fix(_fix(1.3, 0.65, 0.0)).problem is None


def test_an_unplugged_receiver_times_out_and_the_source_drops_down_the_list():
    h = GnssHealth(FRAME)
    sel = OdometrySelector(h)
    _drive(h, 0.0, 3.0)
    assert sel.select(3.0).source == "gnss"
    # No more fixes (unplugged; or only sentences with bad checksums, which the parser drops).
    assert sel.select(4.0).source == "gnss"  # within fix_timeout_s
    d = sel.select(5.5)
    assert d.source == "wheel_imu" and "no fix for" in d.reason and d.gnss_state == "no_fix"
    sel.set_available("wheel_imu", False, 6.0, "IMU silent")
    assert sel.select(6.0).source == "visual"
    sel.set_available("visual", False, 6.5, "VO failing")
    d = sel.select(6.5)
    assert d.source == "wheel" and "IMU silent" in d.reason and "VO failing" in d.reason
    # Back up the list only after the recovery time (2 s for non-GNSS sources).
    sel.set_available("wheel_imu", True, 7.0)
    assert sel.select(8.0).source == "wheel"
    assert sel.select(9.0).source == "wheel_imu"
    assert [s for _, s, _ in sel.switches] == ["gnss", "wheel_imu", "visual", "wheel", "wheel_imu"]


def test_slow_drift_is_caught_although_no_step_is_a_jump():
    h = GnssHealth(FRAME)
    _drive(h, 0.0, 12.0)
    # 0.3 m/s sideways walk-away: 6 cm per fix, far below the jump limit.
    vs = _drive(h, 12.0, 30.0, x0=6.0, fix=lambda t, x, y: _fix(t, x, 0.3 * (t - 12.0)))
    problems = [v.problem for v in vs]
    assert "jump" not in problems
    first = problems.index("drift")
    assert first / 5.0 < 10.0, problems  # within the 10 s window
    assert "m/s" in vs[first].detail


def test_a_receiver_running_ahead_along_the_travel_is_caught_in_seconds_and_wheel_slip_is_not():
    h = GnssHealth(FRAME)
    _drive(h, 0.0, 12.0, speed=0.4)
    # 0.25 m/s ahead along the travel, what GNSS odometry turns into distance: the short window
    vs = _drive(h, 12.0, 20.0, speed=0.4, x0=4.8, fix=lambda t, x, y: _fix(t, x + 0.25 * (t - 12.0), y))
    problems = [v.problem for v in vs]
    first = problems.index("drift")
    assert first / 5.0 < 3.0 and "along the travel" in vs[first].detail, problems
    slip = GnssHealth(FRAME)  # a slip burst: the wheels 25 % fast for 2 s, the receiver right
    _drive(slip, 0.0, 12.0, speed=0.4)
    vs = _drive(slip, 12.0, 14.0, speed=0.5, x0=4.8, fix=lambda t, x, y: _fix(t, 4.8 + 0.4 * (t - 12.0), 0.0))
    assert all(v.problem is None for v in vs), [v.detail for v in vs if v.problem]


# -- on a simulated drive: the filter keeps localizing through GNSS faults ----------------------

@pytest.fixture(scope="module")
def drive():
    m = make_block_map(rows=6, trees_per_row=40, seed=3, jitter_m=0.1)
    rng = np.random.default_rng(5)
    world = World.from_map(m, rng=rng)
    sim = simulate_run(world, row_traversal(world, 2, 1, rng), rng=rng)
    return m, sim, rundata_from_sim(sim, "alley 2")


def _run_with_faults(m, sim, run, gx, gy, use_health):
    """The filter over the drive with GNSS odometry, its source chosen by the health monitor
    (or always GNSS); returns the per-frame errors, sources and the selector."""
    g, imu, w = sim.gnss, sim.imu, sim.wheel
    incs = dict(run.increments)
    incs["gnss"] = odo.gnss_increments(run.frame_t_s, g.t_s, gx, gy, imu.t_s, imu.yaw_rad)
    lon, lat = m.frame.to_lonlat(gx, gy)
    fixes = [GnssFix(float(t), float(t), float(la), float(lo), None, 1, 14, 0.9, None, None)
             for t, la, lo in zip(g.t_s, lat, lon)]
    w_yaw = odo.imu_heading_at(w.t_s, imu.t_s, imu.yaw_rad)
    w_d = np.concatenate([[0.0], 0.5 * (w.v_mps[1:] + w.v_mps[:-1]) * np.diff(w.t_s)])
    health = GnssHealth(m.frame)
    sel = OdometrySelector(health)
    pf = ParticleFilter(m, FilterParams.for_odometry("gnss"), np.random.default_rng(2))
    x0, y0 = run.truth_xy_m[0]
    h0 = float(run.truth_heading_rad[0])
    pf.initialize(StartArea(x0, y0, 1.0, 1.0, h0, h0, math.radians(10), False))
    iw = ig = 0
    errs, srcs = [], []
    for k in range(len(run)):
        t = run.frame_t_s[k]
        while iw < len(w.t_s) and w.t_s[iw] <= t + 1e-9:
            health.on_motion(w.t_s[iw], w_d[iw], w_yaw[iw])
            iw += 1
        while ig < len(fixes) and fixes[ig].receipt_s <= t + 1e-9:
            health.on_fix(fixes[ig])
            ig += 1
        src = sel.select(t).source if use_health else "gnss"
        srcs.append(src)
        if k > 0:
            inc = incs[src]
            pf.predict(inc.distance_m[k], inc.dheading_rad[k], t - run.frame_t_s[k - 1],
                       noise=DEFAULT_MOTION_NOISE[src], noise_scale=float(inc.noise_scale[k]))
        pf.update(*run.observations(k), run.imu_heading_rad[k] if USES_IMU[src] else None)
        e = pf.estimate()
        errs.append(math.hypot(e.x_m - run.truth_xy_m[k, 0], e.y_m - run.truth_xy_m[k, 1]))
    return np.array(errs), srcs, sel


def test_a_20_m_jump_switches_to_wheel_imu_and_the_filter_stays_within_half_a_metre(drive):
    m, sim, run = drive
    g = sim.gnss
    h = float(run.truth_heading_rad[0])
    gx, gy = g.x_m.copy(), g.y_m.copy()
    jumped = (g.t_s >= 40.0) & (g.t_s < 55.0)  # 20 m along the row for 15 s, then back
    gx[jumped] += 20.0 * math.cos(h)
    gy[jumped] += 20.0 * math.sin(h)
    errs, srcs, sel = _run_with_faults(m, sim, run, gx, gy, use_health=True)
    switch = [(t, s, why) for t, s, why in sel.switches if t >= 39.0]
    t_off, src, why = switch[0]
    assert src == "wheel_imu" and "jump" in why
    assert t_off - 40.0 <= 0.3  # within 3 fixes at 10 Hz
    k40 = int(np.searchsorted(run.frame_t_s, 40.0))
    assert srcs[k40 - 1] == "gnss"  # it was in use up to the jump
    # Back to GNSS only after the jump back, the drift window and recover_s of clean fixes.
    t_back = [t for t, s, _ in switch if s == "gnss"]
    assert t_back and 65.0 <= t_back[0] <= 80.0
    print(f"max error {errs.max():.3f} m; switches {[(round(float(t), 1), s) for t, s, _ in sel.switches]}")
    assert errs.max() < 0.5
    blind, _, _ = _run_with_faults(m, sim, run, gx, gy, use_health=False)
    assert blind.max() > 5.0  # the same drive with the jump fed to the filter


def test_a_slow_drift_is_dropped_and_the_filter_stays_within_half_a_metre(drive):
    m, sim, run = drive
    g = sim.gnss
    h = float(run.truth_heading_rad[0]) + 1.0
    gx, gy = g.x_m.copy(), g.y_m.copy()
    late = g.t_s >= 40.0
    gx[late] += 0.2 * (g.t_s[late] - 40.0) * math.cos(h)
    gy[late] += 0.2 * (g.t_s[late] - 40.0) * math.sin(h)
    errs, srcs, sel = _run_with_faults(m, sim, run, gx, gy, use_health=True)
    t_off, src, why = next(s for s in sel.switches if s[0] >= 39.0)
    # suspect first (the short along-track window, no recovery wait), then judged a drift
    assert src == "wheel_imu" and ("drift" in why or "suspect" in why) and t_off - 40.0 < 12.0
    assert sel.health.counts["drift"] > 0 and srcs[-1] == "wheel_imu"
    assert errs.max() < 0.5
    blind, _, _ = _run_with_faults(m, sim, run, gx, gy, use_health=False)
    assert blind[-1] > 2.0


def _health_over(m, sim, gx, gy):
    """GnssHealth fed the drive's wheels (with the IMU heading) and fixes at (gx, gy): the health,
    and per fix whether GNSS was usable."""
    g, imu, w = sim.gnss, sim.imu, sim.wheel
    lon, lat = m.frame.to_lonlat(gx, gy)
    w_yaw = odo.imu_heading_at(w.t_s, imu.t_s, imu.yaw_rad)
    w_d = np.concatenate([[0.0], 0.5 * (w.v_mps[1:] + w.v_mps[:-1]) * np.diff(w.t_s)])
    health, iw, usable = GnssHealth(m.frame), 0, []
    for t, la, lo in zip(g.t_s, lat, lon):
        while iw < len(w.t_s) and w.t_s[iw] <= t:
            health.on_motion(w.t_s[iw], w_d[iw], w_yaw[iw])
            iw += 1
        health.on_fix(GnssFix(float(t), float(t), float(la), float(lo), None, 1, 14, 0.9, None, None))
        usable.append(health.usable(float(t)))
    return health, np.array(usable)


def test_on_a_clean_drive_nothing_is_a_fault_and_a_run_ahead_is_passed_over_within_a_second_and_a_half(drive):
    m, sim, run = drive
    g = sim.gnss
    health, usable = _health_over(m, sim, g.x_m, g.y_m)
    late = g.t_s > 5.0  # after the start-up wait
    print(f"clean: suspect {health.suspects} fixes, GNSS unusable {1 - usable[late].mean():.3f} of the time")
    assert not any(health.counts.values()) and usable[late].mean() > 0.95  # short suspect spells only
    h = float(run.truth_heading_rad[0])
    gx, gy = g.x_m.copy(), g.y_m.copy()
    on = g.t_s >= 40.0
    gx[on] += 0.25 * (g.t_s[on] - 40.0) * math.cos(h)  # 0.25 m/s ahead along the row
    gy[on] += 0.25 * (g.t_s[on] - 40.0) * math.sin(h)
    health, usable = _health_over(m, sim, gx, gy)
    passed_over = g.t_s[on][~usable[on]]
    assert passed_over.size and passed_over[0] - 40.0 <= 1.5, passed_over[:3]
    assert health.counts["drift"] > 0 and not usable[g.t_s > 45.0].any()  # then judged a drift for good
    print(f"run-ahead: passed over {passed_over[0] - 40.0:.2f} s after it began")


# -- settings --------------------------------------------------------------------------------------

def test_settings_validation_names_the_section_and_key():
    assert GnssHealthSettings().validate().sources == ("gnss", "wheel_imu", "visual", "wheel")
    with pytest.raises(ConfigError) as e:
        GnssHealthSettings(preference="gnss,lidar").validate("appliance.toml")
    assert e.value.section == "gnss_health" and e.value.key == "preference" and "lidar" in str(e.value)
    with pytest.raises(ConfigError) as e:
        GnssHealthSettings(preference="gnss,gnss").validate()
    assert e.value.key == "preference"
    with pytest.raises(ConfigError) as e:
        GnssHealthSettings(jump_base_m=-1.0).validate("a.toml")
    assert e.value.key == "jump_base_m" and "a.toml" in str(e.value)
    with pytest.raises(ConfigError) as e:
        GnssHealthSettings.from_mapping({"jump_m": 2.0}, "a.toml")
    assert e.value.key == "jump_m" and "jump_base_m" in str(e.value)
    s = GnssHealthSettings.from_mapping({"preference": "wheel_imu,wheel", "recover_s": 5}, "a.toml")
    assert s.sources == ("wheel_imu", "wheel") and s.recover_s == 5.0
