"""Power-on start policy (checkpoint, first GNSS fix, configured area / whole map) and the lost
detector: a kidnapped vehicle is noticed and found again by a global re-initialisation."""

import math
from dataclasses import replace

import numpy as np
import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.evaluation.simulated import rundata_from_sim
from seetree_appliance.localization.filter import ParticleFilter
from seetree_appliance.localization.params import FilterParams, StartArea
from seetree_appliance.runtime.checkpoint import CheckpointPose, CheckpointRead
from seetree_appliance.runtime.startup import (LostDetector, StartupSettings, choose_start, frame_fit,
                                               global_start, recovery_start, whole_map_area)
from seetree_appliance.sensors.samples import GnssFix
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.trajectory import row_traversal
from seetree_appliance.sim.world import World

from conftest import make_block_map

MAP = make_block_map(rows=6, trees_per_row=40)
ROW_H = MAP.row_axes[0].heading_rad


def _fix_at(x, y, hdop=0.9, quality=1):
    lon, lat = MAP.frame.to_lonlat(x, y)
    return GnssFix(0.0, 0.0, float(lat), float(lon), None, quality, 12, hdop, None, None)


def _pose(x=5.0, y=6.0, heading=0.5, sd=0.05):
    return CheckpointPose(x, y, heading, sd, sd, 0.02, True, 2, 2010, "wheel_imu", 1.0e9)


def _inside(area: StartArea, xy) -> np.ndarray:
    c, s = math.cos(area.rotation_rad), math.sin(area.rotation_rad)
    rel = np.asarray(xy) - (area.centre_x_m, area.centre_y_m)
    u, v = rel @ (c, s), rel @ (-s, c)
    return (np.abs(u) <= area.width_m / 2 + 1e-9) & (np.abs(v) <= area.height_m / 2 + 1e-9)


def test_a_usable_checkpoint_wins_with_a_small_one_way_area():
    d = choose_start(CheckpointRead(_pose(), "ok", "", 12.0), _fix_at(0.0, 0.0), None, MAP)
    assert d.source == "checkpoint" and not d.is_global
    a = d.area
    assert (a.centre_x_m, a.centre_y_m) == (5.0, 6.0) and a.width_m == a.height_m == 2.0
    assert a.heading_centre_rad == pytest.approx(0.5) and not a.both_directions
    assert a.heading_range_rad == pytest.approx(math.radians(20.0))
    assert d.n_particles == 800 and "12 s old" in d.reason and "tree 2010" in d.reason
    # An uncertain saved pose widens the square (4 SDs).
    assert choose_start(_pose(sd=1.0), None, None, MAP).area.width_m == pytest.approx(4.0)


def test_without_a_usable_checkpoint_the_first_fix_gives_the_papers_100_m2_area():
    fx, fy = MAP.xy_m[45] + (0.3, 1.2)
    stale = CheckpointRead(None, "too_old", "900 s old, the limit is 600 s", 900.0)
    d = choose_start(stale, _fix_at(fx, fy), None, MAP)
    assert d.source == "gnss"
    a = d.area
    assert a.centre_x_m == pytest.approx(fx, abs=1e-6) and a.centre_y_m == pytest.approx(fy, abs=1e-6)
    assert a.width_m == a.height_m == 10.0 and a.area_m2 == 100.0
    assert a.rotation_rad == pytest.approx(ROW_H) and a.heading_centre_rad == pytest.approx(ROW_H)
    assert a.both_directions and a.heading_range_rad == pytest.approx(math.radians(10.0))
    assert d.n_particles == 20_000
    assert d.rejected == ("checkpoint too_old: 900 s old, the limit is 600 s",)


@pytest.mark.parametrize("fix,why", [
    (None, "no GNSS fix yet"),
    (GnssFix(0.0, 0.0, None, None, None, 0, 0, None, None, None), "quality 0"),
    (GnssFix(0.0, 0.0, None, None, None, 1, 5, 1.0, None, None), "without a valid position"),
    (_fix_at(20.0, 20.0, hdop=12.0), "HDOP"),
    (_fix_at(2000.0, 0.0), "outside the map"),
    (GnssFix(0.0, 0.0, 46.28, -119.68, None, 1, 5, "?", None, None), "unusable fields"),
])
def test_otherwise_the_whole_map(fix, why):
    d = choose_start(None, fix, None, MAP)
    assert d.source == "configured" and d.is_global and why in d.reason and "whole map" in d.reason
    assert _inside(d.area, MAP.xy_m).all()
    assert d.area.rotation_rad == pytest.approx(ROW_H) and d.area.both_directions
    assert d.n_particles == round(200.0 * d.area.area_m2)


def test_a_configured_area_is_used_and_an_imu_heading_narrows_it():
    conf = StartArea(10.0, 10.0, 30.0, 30.0, ROW_H, ROW_H, math.radians(10), True)
    d = choose_start(None, None, conf, MAP)
    assert d.area == conf and "configured area (30 m x 30 m)" in d.reason
    d = choose_start(None, None, conf, MAP, imu_heading_rad=1.0)
    assert d.area.heading_centre_rad == 1.0 and not d.area.both_directions
    s = StartupSettings(area_centre_x_m=1.0, area_centre_y_m=2.0, area_width_m=20.0, area_height_m=10.0,
                        area_rotation_deg=45.0)
    d = choose_start(None, None, None, MAP, s)
    assert (d.area.centre_x_m, d.area.width_m, d.area.height_m) == (1.0, 20.0, 10.0)
    assert d.area.rotation_rad == pytest.approx(math.pi / 4)


def test_the_whole_map_start_is_capped():
    s = StartupSettings(max_particles=5000)
    d = global_start(MAP, s)
    assert d.n_particles == 5000
    a = whole_map_area(MAP, s)
    assert _inside(a, MAP.xy_m).all() and a.width_m > 39.0 + 2 * s.map_margin_m - 0.1


def test_settings_validation_names_the_section_and_key():
    StartupSettings().validate()
    with pytest.raises(ConfigError) as e:
        StartupSettings(gnss_area_side_m=0.0).validate("appliance.toml")
    assert (e.value.section, e.value.key) == ("startup", "gnss_area_side_m")
    with pytest.raises(ConfigError) as e:
        StartupSettings(area_width_m=10.0).validate()
    assert e.value.key == "area_height_m"
    with pytest.raises(ConfigError) as e:
        StartupSettings.from_mapping({"max_particles": 2.5})
    assert e.value.key == "max_particles"
    assert StartupSettings.from_mapping({"lost_window_frames": 40}).lost_window_frames == 40


class _FakeFilter:
    """Enough of a ParticleFilter for the detector's travel rules (no particles: no fit)."""

    def __init__(self):
        self.converged = False
        self.n_particles = 0


def test_unconverged_too_long_and_a_local_start_that_never_converges():
    s = StartupSettings(lost_unconverged_m=10.0, start_timeout_m=5.0)
    det, pf = LostDetector(s), _FakeFilter()
    empty = (np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool))
    verdicts = [det.update(pf, *empty, 0.1) for _ in range(49)]
    assert not any(v.lost for v in verdicts)
    v = det.update(pf, *empty, 0.2)
    assert v.lost and v.trigger == "no_convergence"
    det.reset(global_start=True)  # a global start is never abandoned for not converging
    assert not any(det.update(pf, *empty, 0.5).lost for _ in range(100))
    pf.converged = True
    det.update(pf, *empty, 0.1)
    pf.converged = False
    verdicts = [det.update(pf, *empty, 0.5) for _ in range(21)]
    assert not verdicts[19].lost and verdicts[20].lost and verdicts[20].trigger == "unconverged"


# -- kidnapping on a simulated drive -------------------------------------------------------------

@pytest.fixture(scope="module")
def orchard():
    m = make_block_map(rows=6, trees_per_row=50, seed=3, jitter_m=0.1)
    rng = np.random.default_rng(1)
    world = World.from_map(m, rng=rng)
    a = rundata_from_sim(simulate_run(world, row_traversal(world, 2, 1, rng), rng=rng), "alley 2")
    b = rundata_from_sim(simulate_run(world, row_traversal(world, 5, 1, rng), rng=rng), "alley 5")
    return m, a, b


def _localize(m, frames, decision, settings, seed=2, odometry="wheel_imu"):
    """The owner loop's start / lost / re-initialise logic over (run, frame) pairs."""
    pf = ParticleFilter(m, FilterParams.for_odometry(odometry), np.random.default_rng(seed))
    pf.initialize(decision.area, decision.n_particles)
    det = LostDetector(settings)
    det.reset(global_start=decision.is_global, start_source=decision.source)
    source = decision.source
    log = []
    for i, (run, k) in enumerate(frames):
        inc = run.increments[odometry]
        d = float(inc.distance_m[k]) if i else 0.0
        if i:
            pf.predict(d, inc.dheading_rad[k], 0.1)
        obs = run.observations(k)
        pf.update(*obs, run.imu_heading_rad[k])
        v = det.update(pf, *obs, d)
        e = pf.estimate()
        log.append((i, math.hypot(e.x_m - run.truth_xy_m[k, 0], e.y_m - run.truth_xy_m[k, 1]), e.converged,
                    e.row, v))
        if v.lost:
            g = recovery_start(m, settings, v, (e.x_m, e.y_m), source, det.travel_since_start_m,
                               run.imu_heading_rad[k])
            pf.initialize(g.area, g.n_particles)
            source = g.source
            det.reset(global_start=source == "global", start_source=source, recovery_origin_xy=(e.x_m, e.y_m))
            v = replace(v, reason=f"{v.reason} -> {source}")
            log[-1] = log[-1][:4] + (v,)
    return log


def test_a_kidnapped_vehicle_is_detected_and_found_again(orchard):
    m, a, b = orchard
    ka = int(np.searchsorted(a.truth_distance_m, 16.0))
    kb = int(np.searchsorted(b.truth_distance_m, 8.5))
    # Frames of alley 2 up to 16 m, then the truth is 3 alleys over and 10 m back, while the
    # odometry goes on as if nothing happened.
    frames = [(a, k) for k in range(ka)] + [(b, k) for k in range(kb, len(b))]
    settings = StartupSettings()
    lon, lat = m.frame.to_lonlat(*a.gnss_xy_m[0])
    start = choose_start(None, GnssFix(0.0, 0.0, float(lat), float(lon), None, 1, 12, 0.9, None, None),
                         None, m, settings)
    assert start.source == "gnss"
    log = _localize(m, frames, start, settings)
    lost = [(i, v) for i, _, _, _, v in log if v.lost]
    assert log[ka - 1][2] and log[ka - 1][1] < 0.3  # converged on the right place before
    assert lost and lost[0][0] >= ka, "no false alarm before the kidnap"
    i_lost, verdict = lost[0]
    print(f"kidnap at frame {ka}, detected at {i_lost} ({verdict.reason})")
    assert verdict.trigger == "surprise" and i_lost - ka < 150  # within 15 s
    # Escalation: first a restart about the (wrong) estimate, which cannot find the vehicle
    # three alleys away; when that fails too, the whole map.
    for i, v in lost:
        print(f"  frame {i}: {v.trigger}: {v.reason[-40:]}")
    assert lost[0][1].reason.endswith("-> recovery") and lost[-1][1].reason.endswith("-> global")
    assert len(lost) <= 3
    i_lost = lost[-1][0]
    assert i_lost - ka < 600  # the global restart within 60 s of the kidnap
    after = [(i, err, row) for i, err, conv, row, _ in log if i > i_lost and conv]
    assert after, "re-converged"
    print(f"re-converged {(after[0][0] - i_lost) / 10:.1f} s after the re-initialisation")
    assert after[0][1] < 0.5 and max(err for _, err, _ in after) < 0.5
    assert log[-1][3] == 4 and log[-1][2]  # beside row 4 (alley 5), converged, at the end


def test_a_checkpoint_from_before_the_vehicle_was_moved_gives_way_to_gnss(orchard):
    """Power-on from a checkpoint in alley 2 while the vehicle was towed to alley 5: the first
    fix is far from the checkpoint, so the start is the fix's 100 m2 area."""
    m, a, b = orchard
    k_saved = int(np.searchsorted(a.truth_distance_m, 20.0))
    saved = CheckpointPose(float(a.truth_xy_m[k_saved, 0]), float(a.truth_xy_m[k_saved, 1]),
                           float(a.truth_heading_rad[k_saved]), 0.05, 0.05, 0.02, True, 1, 1018, "wheel_imu", 0.0)
    settings = StartupSettings()
    kb = int(np.searchsorted(b.truth_distance_m, 5.0))
    lon, lat = m.frame.to_lonlat(*b.gnss_xy_m[kb])
    fix = GnssFix(0.0, 0.0, float(lat), float(lon), None, 1, 12, 0.9, None, None)
    start = choose_start(CheckpointRead(saved, "ok", "", 30.0), fix, None, m, settings)
    assert start.source == "gnss" and "contradicted" in start.rejected[0] and "moved while off" in start.reason
    # A fix near the checkpoint does not contradict it.
    lon, lat = m.frame.to_lonlat(saved.x_m + 3.0, saved.y_m)
    near = GnssFix(0.0, 0.0, float(lat), float(lon), None, 1, 12, 0.9, None, None)
    assert choose_start(saved, near, None, m, settings).source == "checkpoint"
    log = _localize(m, [(b, k) for k in range(kb, len(b))], start, settings, seed=3)
    assert not any(v.lost for *_, v in log)
    assert log[-1][2] and log[-1][1] < 0.5 and log[-1][3] == 4


@pytest.mark.parametrize("along_m,across_m", [(0.2, -0.1), (-0.7, 0.3)])
def test_a_checkpoint_where_the_vehicle_still_is_resumes_at_once(orchard, along_m, across_m):
    m, a, _ = orchard
    k_saved = int(np.searchsorted(a.truth_distance_m, 20.0))
    h = float(a.truth_heading_rad[k_saved])
    dx = along_m * math.cos(h) - across_m * math.sin(h)
    dy = along_m * math.sin(h) + across_m * math.cos(h)
    saved = CheckpointPose(float(a.truth_xy_m[k_saved, 0]) + dx, float(a.truth_xy_m[k_saved, 1]) + dy,
                           h + 0.05, 0.05, 0.05, 0.02, True, 1, 1018, "wheel_imu", 0.0)
    start = choose_start(saved, None, None, m)
    log = _localize(m, [(a, k) for k in range(k_saved, len(a))], start, StartupSettings(), seed=4)
    assert not any(v.lost for *_, v in log)
    first = next(i for i, _, conv, _, _ in log if conv)
    print(f"converged {first / 10:.1f} s after a checkpoint start")
    assert first < 100 and all(err < 0.5 for _, err, conv, _, _ in log[first:])


def test_frame_fit_is_high_on_the_right_trunks_and_low_between_them(orchard):
    m, a, _ = orchard
    pf = ParticleFilter(m, FilterParams.for_odometry("wheel_imu"), np.random.default_rng(0))
    rng = np.random.default_rng(0)
    fits = {0.0: [], 0.5: []}
    for k in range(200, 500, 5):
        obs = a.observations(k)
        if not len(obs[0]):
            continue
        x, y = a.truth_xy_m[k]
        h = float(a.truth_heading_rad[k])
        for shift in fits:  # at the truth, and half a tree spacing along the row
            pf.initialize(StartArea(x + shift * math.cos(h), y + shift * math.sin(h), 0.05, 0.05, h, h,
                                    math.radians(1), False), 100)
            fits[shift].append(frame_fit(pf, *obs, rng))
    good, bad = np.mean(fits[0.0]), np.mean(fits[0.5])
    print(f"mean fit at the truth {good:.2f}, 0.5 m off {bad:.2f} over {len(fits[0.0])} frames")
    assert good > -1.0 and bad < -4.0
    assert frame_fit(pf, np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool), rng) is None


def test_a_drifted_filter_is_found_again_about_its_estimate_not_over_the_whole_map(orchard):
    """The demo's failure before local recovery: a converged filter 0.6 m off after a stretch
    without trunks. The fit fails; the restart about the estimate finds the vehicle within a
    few metres of travel, with no global restart."""
    m, a, _ = orchard
    ka = int(np.searchsorted(a.truth_distance_m, 16.0))
    kj = int(np.searchsorted(a.truth_distance_m, 16.9))  # the truth jumps 0.9 m ahead, odometry does not
    frames = [(a, k) for k in range(ka)] + [(a, k) for k in range(kj, len(a))]
    settings = StartupSettings()
    lon, lat = m.frame.to_lonlat(*a.gnss_xy_m[0])
    start = choose_start(None, GnssFix(0.0, 0.0, float(lat), float(lon), None, 1, 12, 0.9, None, None),
                         None, m, settings)
    log = _localize(m, frames, start, settings)
    lost = [(i, v) for i, _, _, _, v in log if v.lost]
    assert lost and all(v.reason.endswith("-> recovery") for _, v in lost), [v.reason[-30:] for _, v in lost]
    i_lost = lost[-1][0]
    after = [(i, err) for i, err, conv, _, _ in log if i > i_lost and conv]
    assert after and (after[0][0] - i_lost) / 10 < 30  # found again within 30 s (12 m)
    assert max(err for _, err in after) < 0.35
    # Without the local step (recovery_area_side_m = 0) the same drift goes to the global start.
    log = _localize(m, frames, start, StartupSettings(recovery_area_side_m=0.0))
    assert [v for *_, v in log if v.lost][0].reason.endswith("-> global")
