"""`seetree gnss-drift`: the paper's GNSS drift study, the simulated two-receiver drive, and the
receiver field in recordings (docs/gnss-drift.md)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import DataError
from seetree_appliance.gnss_drift.analysis import (
    DriftSettings,
    expected_position,
    slope,
    spline_smooth,
    vehicle_offsets,
)
from seetree_appliance.gnss_drift.simulated import TRUTH_FILE, write_two_receiver_drive
from seetree_appliance.gnss_drift.study import analyse_recording
from seetree_appliance.orchard.frames import MapFrame
from seetree_appliance.orchard.importers import load_any
from seetree_appliance.runtime.recorder import Recorder, RecordingSettings
from seetree_appliance.runtime.recording_reader import read_recording
from seetree_appliance.sensors.samples import GnssFix, Orientation
from seetree_appliance.sim.two_receiver_drive import TwoReceiverDrive

ROOT = Path(__file__).resolve().parents[1]
MAP = ROOT / "maps" / "demo_orchard.geojson"
FRAME = MapFrame.utm(-119.68, 46.28)
LEVER_RTK, LEVER_GNSS = (-0.30, 0.0), (0.20, -0.15)
HEADING_RAD = math.radians(30.0)


# -- the steps on hand-made numbers ------------------------------------------------------------------
def test_expected_position_and_offsets_by_hand():
    # heading north: the lever arm difference (0.5 forward, -0.15 left) points 0.5 north and 0.15 east
    exp = expected_position([[10.0, 20.0]], [math.pi / 2], LEVER_RTK, LEVER_GNSS)
    np.testing.assert_allclose(exp, [[10.15, 20.5]], atol=1e-12)
    ax, tr, eu = vehicle_offsets(exp, exp, [math.pi / 2])
    assert ax[0] == 0.0 and tr[0] == 0.0 and eu[0] == 0.0
    # the paper's example: 0.25 m behind and 0.64 m right of the expected position (heading north:
    # behind is south, right is east)
    ax, tr, eu = vehicle_offsets(exp + [[0.64, -0.25]], exp, [math.pi / 2])
    np.testing.assert_allclose([ax[0], tr[0], eu[0]], [-0.25, -0.64, math.hypot(0.25, 0.64)], atol=1e-12)
    # heading east turns the same map offset into 0.64 forward, 0.25 right
    ax, tr, _ = vehicle_offsets([[0.64, -0.25]], [[0.0, 0.0]], [0.0])
    np.testing.assert_allclose([ax[0], tr[0]], [0.64, -0.25], atol=1e-12)


def test_spline_smoothing_on_known_data():
    t = np.arange(40) * 0.1
    line = 3.0 + 0.4 * t
    # a straight line comes back exactly, at the readings and between them
    np.testing.assert_allclose(spline_smooth(t, line, t), line, atol=1e-9)
    np.testing.assert_allclose(spline_smooth(t, line, [0.05, 1.234]), 3.0 + 0.4 * np.array([0.05, 1.234]), atol=1e-9)
    # a kink: the value at a reading is the least-squares line of it and 5 readings each side ...
    kink = np.where(t < 2.0, 0.0, 0.3 * (t - 2.0))
    k = 20
    got = spline_smooth(t, kink, t[k:k + 1])[0]
    want = np.polyval(np.polyfit(t[k - 5:k + 6], kink[k - 5:k + 6], 1), t[k])
    assert got == pytest.approx(want, abs=1e-9) and got > kink[k] + 0.005  # smoothed, not the reading itself
    # ... between readings, of the 5 before and 5 after; at an end the window slides inwards
    te = 2.05
    want = np.polyval(np.polyfit(t[16:26], kink[16:26], 1), te)
    assert spline_smooth(t, kink, [te])[0] == pytest.approx(want, abs=1e-9)
    end = np.polyval(np.polyfit(t[:11], kink[:11] + t[:11] ** 2, 1), t[1])
    assert spline_smooth(t, kink + t ** 2, t[1:2])[0] == pytest.approx(end, abs=1e-9)
    # white noise of 2 cm is cut to about 2 cm / sqrt(11)
    rng = np.random.default_rng(4)
    tn = np.arange(2000) * 0.1
    noisy = 0.4 * tn + rng.normal(0.0, 0.02, tn.size)
    resid = spline_smooth(tn, noisy, tn) - 0.4 * tn
    assert 0.004 < resid[10:-10].std() < 0.0085


# -- hand-made recordings ----------------------------------------------------------------------------
def _fix(t, xy, quality, receiver, speed_mps=None, course_deg=None):
    lon, lat = FRAME.to_lonlat(xy[0], xy[1])
    return GnssFix(t, None, float(lat), float(lon), None, quality, 20, 0.7, speed_mps, course_deg, receiver=receiver)


def _heading(t, h):
    return Orientation(t, t, (0.0, 0.0, math.sin(h / 2), math.cos(h / 2)), h, h, 0.01, 3)


def _straight_drive(offset_vehicle=(0.0, 0.0), heading=HEADING_RAD, duration_s=60.0, receivers=("rtk", "gnss"),
                    rtk_quality=4, imu=True, offset_rate_mps=0.0, velocity=False):
    """Samples of a vehicle driving straight at 0.4 m/s with a constant uncorrected offset
    (axial, transverse), exact numbers (no noise). `offset_rate_mps` makes the offset grow along
    the heading; `velocity` gives the uncorrected fixes the true speed and course."""
    c, s = math.cos(heading), math.sin(heading)
    rot = lambda v: (c * v[0] - s * v[1], s * v[0] + c * v[1])
    conv = FRAME.grid_convergence_rad(-119.68, 46.28)
    course = (90.0 - math.degrees(heading - conv)) % 360.0 if velocity else None
    items = []
    for k in range(int(duration_s * 10) + 1):
        t = 100.0 + 0.1 * k
        ref = (5.0 + 0.4 * 0.1 * k * c, 7.0 + 0.4 * 0.1 * k * s)
        for name, arm, q, extra, dt in ((receivers[0], LEVER_RTK, rtk_quality, (0.0, 0.0), 0.03),
                                        (receivers[1], LEVER_GNSS, 1, (offset_vehicle[0] + offset_rate_mps * 0.1 * k,
                                                                       offset_vehicle[1]), 0.0)):
            tt = t + dt
            p = rot((arm[0] + extra[0], arm[1] + extra[1]))
            v = (0.4, course) if (velocity and q == 1) else (None, None)
            items.append(_fix(tt, (ref[0] + 0.4 * dt * c + p[0], ref[1] + 0.4 * dt * s + p[1]), q, name, *v))
        if imu and k % 5 == 0:
            items.append(_heading(t, heading))
    return sorted(items, key=lambda x: x.receipt_s)


def _record(directory: Path, items, antennas=True, wall_ns=1_800_000_000 * 10**9) -> Path:
    meta = {"gnss_antennas": json.dumps({"rtk": LEVER_RTK, "gnss": LEVER_GNSS})} if antennas else {}
    rec = Recorder(directory, RecordingSettings(directory=str(directory), min_free_mb=0.0), metadata=meta,
                   wall_ns=lambda: wall_ns).start()
    for item in items:
        rec.record(item)
    assert rec.close(timeout_s=10.0) and rec.stats()["drops"] == 0
    return directory


def test_zero_drift_gives_zero_offset_and_a_known_offset_comes_back(tmp_path):
    rec = _record(tmp_path / "zero", _straight_drive())
    back = {f.receiver for f in read_recording(rec, kinds=["gnss"])}
    assert back == {"rtk", "gnss"}  # the receiver field is recorded and read back
    report = analyse_recording(rec, DriftSettings())
    assert [r.index for r in report.runs] == [1] and report.streams.corrected == "rtk"
    run = report.runs[0]
    assert run.duration_s > 59.0
    assert np.max(np.abs(run.euclidean_m)) < 1e-6
    assert report.streams.frame_source.startswith("UTM")  # no map given: the fixes' own UTM zone
    # the paper's example offset, 0.25 m behind and 0.64 m right, at a heading of 30 degrees
    report = analyse_recording(_record(tmp_path / "known", _straight_drive((-0.25, -0.64))), DriftSettings())
    run = report.runs[0]
    np.testing.assert_allclose(run.axial_m, -0.25, atol=1e-6)
    np.testing.assert_allclose(run.transverse_m, -0.64, atol=1e-6)
    assert abs(run.summary()["drift_rate_mps"]) < 1e-6
    # the wrong lever arm (options override the metadata) shows up as an offset of that size
    report = analyse_recording(rec, DriftSettings(uncorrected_antenna_xy_m=(0.20, 0.15)))
    np.testing.assert_allclose(report.runs[0].transverse_m, -0.30, atol=1e-6)


def test_gnss_odometry_drift_both_ways_against_the_rtk_track(tmp_path, capsys):
    # The fixes walk forward at 1 cm/s (a drifting offset); the receiver's velocity is the truth.
    rec = _record(tmp_path / "walk", _straight_drive(offset_rate_mps=0.01, velocity=True))
    od = analyse_recording(rec, DriftSettings()).drive["odometry_drift"]
    assert set(od) == {"10", "30", "60"}
    for key, horizon_s in (("10", 10.0), ("30", 30.0)):
        fixes, vel = od[key]["fixes"], od[key]["velocity"]
        assert fixes["median_abs_m"] == pytest.approx(0.01 * horizon_s, abs=1e-4)
        assert vel["median_abs_m"] < 1e-3 and vel["p95_abs_m"] < 1e-3  # NMEA's rounding at most
        assert fixes["windows"] == vel["windows"] == int(60.0 - horizon_s) + 1
    assert od["60"]["fixes"]["windows"] == 1  # one 60 s window fits a 60 s run
    # Without speed and course in the fixes there is no velocity to judge, and the report says so.
    rec = _record(tmp_path / "no_velocity", _straight_drive(offset_rate_mps=0.01))
    od = analyse_recording(rec, DriftSettings()).drive["odometry_drift"]
    assert od["10"]["velocity"] == {"windows": 0, "median_abs_m": None, "p95_abs_m": None}
    assert main(["gnss-drift", "--recording", str(rec)]) == 0
    assert "velocity - (no speed/course in the fixes)" in capsys.readouterr().out


def test_a_recording_of_two_sessions_needs_one_chosen(tmp_path):
    rec = _record(tmp_path / "two", _straight_drive())
    _record(rec, _straight_drive((0.1, 0.0)), wall_ns=1_800_000_100 * 10**9)  # a restart: a new session
    sessions = read_recording(rec).sessions()
    assert len(sessions) == 2
    with pytest.raises(DataError, match="2 recorder sessions"):
        analyse_recording(rec)
    report = analyse_recording(rec, DriftSettings(session=sessions[1]))
    np.testing.assert_allclose(report.runs[0].axial_m, 0.1, atol=1e-6)  # the second session's offset only


@pytest.mark.parametrize("case, message", [
    ("one_receiver", "one receiver only"),
    ("no_rtk", "RTK fixes"),
    ("no_imu", "no IMU heading"),
    ("no_fixes", "no GNSS fixes at all"),
    ("no_lever_arms", "lever arm of --corrected-antenna"),
])
def test_unusable_recordings_get_a_clear_error(tmp_path, capsys, case, message):
    items = {"one_receiver": lambda: [x for x in _straight_drive()
                                      if not isinstance(x, GnssFix) or x.receiver == "gnss"],
             "no_rtk": lambda: _straight_drive(rtk_quality=1),
             "no_imu": lambda: _straight_drive(imu=False),
             "no_fixes": lambda: [x for x in _straight_drive() if isinstance(x, Orientation)],
             "no_lever_arms": lambda: _straight_drive()}[case]()
    rec = _record(tmp_path / case, items[:300], antennas=case != "no_lever_arms")
    assert main(["gnss-drift", "--recording", str(rec)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(rec) in err and "Traceback" not in err
    with pytest.raises(DataError, match=message):
        analyse_recording(rec)


def test_format_2_recordings_still_read_with_the_default_receiver(tmp_path):
    """A segment written before GnssFix had `receiver` (format 2) reads back as receiver "gnss"."""
    from mcap.writer import Writer

    from seetree_appliance.runtime.recording_reader import (
        ROLES,
        schema_data,
        to_msg,
        typestore,
    )

    ts = typestore()
    legacy = "seetree_msgs/msg/GnssFixFormat2"
    fix = GnssFix(5.0, 6.0, 46.28, -119.68, None, 1, 12, 0.9, None, None, None, None, None)
    msg = ts.types[legacy](none_mask=to_msg("seetree_msgs/msg/GnssFix", fix).none_mask,
                           **{k: getattr(to_msg("seetree_msgs/msg/GnssFix", fix), k)
                              for k in ("receipt_s", "device_time_s", "lat_deg", "lon_deg", "altitude_m", "fix_quality",
                                        "satellites", "hdop", "speed_mps", "course_deg", "lat_sd_m", "lon_sd_m",
                                        "date_utc")})
    path = tmp_path / "seetree-000001-20261213T120000Z.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="format-2 test")
        w.add_metadata("seetree_recording", {"format": "seetree-recording/2", "session": "old"})
        sid = w.register_schema("seetree_msgs/msg/GnssFix", "ros2msg", schema_data(legacy))
        cid = w.register_channel(ROLES["gnss"][0], "cdr", sid, {"seetree_role": "gnss"})
        w.add_message(cid, 1, bytes(ts.serialize_cdr(msg, legacy)), 1, 1)
        w.finish()
    (back,) = list(read_recording(path))
    assert back == fix and back.receiver == "gnss"


# -- the simulated drive -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    out = tmp_path_factory.mktemp("drift") / "rec"
    assert main(["gnss-drift", "--simulate", str(out), "--runs", "3", "--seed", "2", "--max-run-s", "70",
                 "--map", str(MAP)]) == 0
    return out


def test_simulated_drive_is_a_recording_with_two_receivers(drive):
    fixes = [x for x in read_recording(drive, kinds=["gnss"])]
    by = {r: [f for f in fixes if f.receiver == r] for r in ("rtk", "gnss")}
    assert len(by["rtk"]) > 1500 and len(by["gnss"]) > 1500 and len(fixes) == len(by["rtk"]) + len(by["gnss"])
    assert {f.fix_quality for f in by["rtk"]} == {4} and {f.fix_quality for f in by["gnss"]} == {1}
    with pytest.raises(DataError, match="already holds a recording"):
        write_two_receiver_drive(load_any(MAP), drive, TwoReceiverDrive(runs=1))


def test_drift_rate_recovered_within_10_percent(drive, tmp_path, capsys):
    """Done when: the command recovers the simulated offset's drift rate within 10 % on each run."""
    out = tmp_path / "report.json"
    assert main(["gnss-drift", "--recording", str(drive), "--json", str(out), "--plots", str(tmp_path / "png")]) == 0
    assert "recovered within" in capsys.readouterr().out
    report = json.loads(out.read_text())
    runs = report["runs"]
    assert len(runs) == 3 and report["receivers"] == {"corrected": "rtk", "uncorrected": "gnss"}
    for r in runs:
        t = r["truth"]
        assert t["drift_rate_mps"] > 0.001  # the drift is there to be found
        assert abs(r["drift_rate_mps"] - t["drift_rate_mps"]) <= 0.10 * t["drift_rate_mps"], r
        # the offsets themselves are right to the lever arm times the IMU's heading error (a few cm)
        assert abs(r["axial_mean_m"] - t["axial_mean_m"]) < 0.08
        assert abs(r["transverse_mean_m"] - t["transverse_mean_m"]) < 0.08
    assert report["truth"]["run_drift_rate_error_pct_max_abs"] <= 10.0
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == ["gnss-drift-boxplots.png", "gnss-drift-offset.png",
                                                                   "gnss-drift-rate.png"]
    assert all((tmp_path / "png" / n).stat().st_size > 10_000 for n in ("gnss-drift-offset.png",))


def test_the_simulated_receivers_velocity_odometry_drifts_as_its_model_says(drive):
    truth = json.loads((drive / TRUTH_FILE).read_text())
    od = analyse_recording(drive).drive["odometry_drift"]["10"]
    # 10 s of 10 Hz velocity: white noise sums to sd * 0.1 s * sqrt(100), the slow error to sd * 10 s
    along_sd_m = math.hypot(truth["velocity_noise_sd_mps"] * 0.1 * 10.0, truth["velocity_bias_sd_mps"] * 10.0)
    expected_median_m = 0.6745 * along_sd_m  # the median |x| of a normal variable
    assert od["velocity"]["windows"] == od["fixes"]["windows"] > 100
    assert od["velocity"]["median_abs_m"] == pytest.approx(expected_median_m, rel=0.35)
    # the fixes' random-walk offset moves more in 10 s (0.16 m SD per axis) than the velocity errs
    assert od["fixes"]["median_abs_m"] > 1.5 * od["velocity"]["median_abs_m"]


def test_configured_linear_drift_recovered_without_the_random_walk(tmp_path):
    rec = tmp_path / "linear"
    drive = TwoReceiverDrive(runs=2, seed=5, max_run_s=60.0, walk_sd_m=0.0, drift_rate_m_per_min=0.3,
                             drift_direction_deg=-70.0)
    write_two_receiver_drive(load_any(MAP), rec, drive)
    truth = json.loads((rec / TRUTH_FILE).read_text())
    assert truth["drift_rate_mps"] == pytest.approx(0.005)
    report = analyse_recording(rec)
    want = np.array(drive.drift_velocity_mps)
    for run in report.runs:
        got = slope(run.t_s, run.offset_map_xy_m)
        assert np.hypot(*(got - want)) < 0.10 * np.hypot(*want), (got, want)
    assert abs(report.drive["pooled_drift_rate_mps"] - 0.005) < 0.0005
