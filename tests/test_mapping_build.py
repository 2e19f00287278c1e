"""`seetree map build`: a map from a small simulated mapping drive, scored against its truth;
the pieces (heading alignment, association, rows) on synthetic data; refused inputs.

The drive renders ~90 frames (a 10-tree row seen from both its alleys, 2 fps at 1 m/s) and
runs the shipped model on them: about 10 s on the 2-core development machine.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import ConfigError, DataError
from seetree_appliance.mapping.build import read_drive
from seetree_appliance.mapping.compare import compare_maps, match_one_to_one
from seetree_appliance.mapping.fuse import Detections, fuse_detections
from seetree_appliance.mapping.rows import assign_rows, row_direction, row_ids
from seetree_appliance.mapping.settings import MappingSettings, Rig
from seetree_appliance.mapping.track import SessionTrack
from seetree_appliance.orchard.generate import OrchardRecipe, generate_orchard
from seetree_appliance.orchard.geojson_io import load_map, save_map
from seetree_appliance.runtime.recorder import Recorder, RecordingSettings
from seetree_appliance.sensors.samples import GnssFix, Orientation, RgbdFrame
from seetree_appliance.sim.mapping_drive import MappingDriveSpec, write_mapping_drive

MODEL = Path(__file__).resolve().parents[1] / "models" / "trunks.onnx"
VEHICLE_TOML = """
[camera]
lever_arm_x_m = 0.0
lever_arm_y_m = -0.3
lever_arm_z_m = 0.6
[gnss]
antenna_x_m = -0.6
antenna_y_m = 0.0
[perception]
providers = "cpu"
"""


def small_truth() -> "OrchardMap":  # noqa: F821
    return generate_orchard(OrchardRecipe(rows=3, trees_per_row=10, post_every=5, missing_fraction=0.0,
                                          replant_fraction=0.0, seed=11), name="small")


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """The middle row of a 3-row block, driven from alley 1 (against the rows) and alley 2 (along)."""
    d = tmp_path_factory.mktemp("mapping_drive")
    truth = small_truth()
    save_map(truth, d / "truth.geojson")
    summary = write_mapping_drive(truth, d / "rec", MappingDriveSpec(legs=((1, -1), (2, 1)), fps=2.0, seed=5,
                                                                     model_path=str(MODEL)))
    return d, truth, summary


def test_mapping_drive_is_a_real_recording_with_rtk_and_the_vehicle_config(drive):
    d, truth, summary = drive
    assert summary.legs == ((1, -1), (2, 1)) and 60 <= summary.frames <= 130
    rec = read_drive(d / "rec")
    assert set(rec.fix_qualities) == {4} and rec.rtk_fixes == summary.gnss_fixes
    assert rec.imu_samples == summary.imu_samples
    assert rec.config.rig.antenna_xyz_m == (-0.6, 0.0, 2.0)
    assert rec.config.rig.camera_xyz_m[:2] == (0.0, -0.3)


def test_build_on_a_small_simulated_drive_finds_the_row_accurately(drive, capsys):
    d, truth, _ = drive
    out, report = d / "built.geojson", d / "build.json"
    assert main(["map", "build", "--recording", str(d / "rec"), "--out", str(out), "--truth",
                 str(d / "truth.geojson"), "--json", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "trees found" in printed and "spurious" in printed
    built = load_map(out)  # the file validates (load_map checks every feature)
    rep = json.loads(report.read_text())
    c = rep["comparison"]
    # The driven area is the middle row (seen from both sides); the outer rows face away from the camera.
    middle = truth.rows == truth.row_numbers[1]
    assert c["trees_in_area"] == int((middle & ~truth.is_post).sum())
    assert c["found_fraction"] >= 0.9
    assert c["spurious"] <= 1
    assert c["position_error_median_m"] <= 0.05
    assert c["width_error_median_abs_m"] <= 0.003
    match, _ = match_one_to_one(truth.with_frame(built.frame).xy_m, built.xy_m, 0.3)
    seen = match >= 0
    assert np.all(truth.rows[seen] == truth.row_numbers[1])
    for o in built.objects:
        assert o.extra["observations"] >= 2 and o.extra["position_sd_m"] >= 0
        assert "width_sd_m" in o.extra and isinstance(o.extra["review"], bool)
        if o.extra["review"]:
            assert o.extra["review_reason"]
    # Most trunks of the middle row are seen from both of its alleys.
    assert np.mean([o.extra["sides"] == 2 for o in built.objects]) >= 0.8
    assert len(set(built.rows.tolist())) == 1
    # The comparison command agrees with the one the build printed.
    assert main(["map", "compare", str(out), str(d / "truth.geojson"), "--recording", str(d / "rec")]) == 0
    assert f"{c['trees_found']} of {c['trees_in_area']}" in capsys.readouterr().out
    # An existing map is not overwritten by accident.
    assert main(["map", "build", "--recording", str(d / "rec"), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_a_config_without_the_lever_arm_is_refused(drive, tmp_path, capsys):
    d, _, _ = drive
    cfg = tmp_path / "no_lever_arm.toml"
    cfg.write_text("[camera]\nlever_arm_x_m = 0.0\nlever_arm_y_m = -0.3\n")
    with pytest.raises(ConfigError, match=r"gnss\.antenna_x_m, gnss\.antenna_y_m are missing"):
        read_drive(d / "rec", config_path=str(cfg))
    assert main(["map", "build", "--recording", str(d / "rec"), "--out", str(tmp_path / "m.geojson"),
                 "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "lever arm is not stated" in err and "Traceback" not in err
    assert not (tmp_path / "m.geojson").exists()


# -- bad recordings, written directly -----------------------------------------------------------------
def _tiny_recording(path: Path, *, quality: int = 4, frames: int = 2, gnss: int = 30, imu: int = 60,
                    config: str | None = VEHICLE_TOML) -> Path:
    now = [0]
    meta = {"config_toml": config} if config is not None else {}
    rec = Recorder(path, RecordingSettings(directory=str(path), foxglove_views=False), clock_ns=lambda: now[0],
                   wall_ns=lambda: 1_781_517_600_000_000_000 + now[0], metadata=meta).start()
    assert rec.wait_ready(5.0)
    for k in range(gnss):
        now[0] = k * 100_000_000
        rec.record(GnssFix(k * 0.1, None, 46.28 + 1e-6 * k, -119.68, 250.0, quality, 20, 0.7, 1.0, 90.0, 0.01, 0.01))
    for k in range(imu):
        rec.record(Orientation(k * 0.05, None, (0.0, 0.0, 0.0, 1.0), 0.0, 0.0, 0.01, 3))
    for k in range(frames):
        rec.record(RgbdFrame(1.0 + k, None, k + 1, np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.uint16),
                             0.001, 60.0, 60.0, 32.0, 24.0))
    assert rec.flush(10.0)
    rec.close(5.0)
    return path


def test_a_recording_without_rtk_fixes_is_refused(tmp_path, capsys):
    rec = _tiny_recording(tmp_path / "rec", quality=1)
    with pytest.raises(DataError, match=r"none of its 30 GNSS fixes is RTK \(quality 1: 30\)"):
        read_drive(rec)
    assert main(["map", "build", "--recording", str(rec), "--out", str(tmp_path / "m.geojson")]) == 2
    err = capsys.readouterr().err
    assert "RTK" in err and str(rec) in err and "Traceback" not in err


def test_a_recording_without_frames_or_config_is_refused(tmp_path, capsys):
    rec = _tiny_recording(tmp_path / "noframes", frames=0)
    assert main(["map", "build", "--recording", str(rec), "--out", str(tmp_path / "m.geojson"),
                 "--model", str(MODEL)]) == 2
    assert "holds no camera frames" in capsys.readouterr().err
    rec = _tiny_recording(tmp_path / "noconfig", config=None)
    with pytest.raises(DataError, match="holds no appliance config"):
        read_drive(rec)
    rec = _tiny_recording(tmp_path / "noimu", imu=0)
    with pytest.raises(DataError, match="no IMU orientation"):
        read_drive(rec)
    with pytest.raises(DataError, match="no such file or directory"):
        read_drive(tmp_path / "nothing_here")


def test_build_rejects_a_missing_model(tmp_path, capsys):
    rec = _tiny_recording(tmp_path / "rec")
    assert main(["map", "build", "--recording", str(rec), "--out", str(tmp_path / "m.geojson"),
                 "--model", str(tmp_path / "nope.onnx")]) == 2
    assert "nope.onnx: no such file" in capsys.readouterr().err


# -- the pieces on synthetic data ---------------------------------------------------------------------
def test_heading_offset_is_found_against_the_rtk_track_and_the_lever_arm_applied():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 120.0, 0.1)
    heading = math.radians(30.0) + 0.02 * np.sin(t / 7.0)  # a gently wobbling straight drive
    rig = Rig((-0.6, 0.0, 2.0), (0.0, -0.3, 0.6), -math.pi / 2)
    v = 1.0
    vx = np.cumsum(v * np.cos(heading)) * 0.1
    vy = np.cumsum(v * np.sin(heading)) * 0.1
    ant = np.column_stack([vx - 0.6 * np.cos(heading), vy - 0.6 * np.sin(heading)])
    ant_meas = ant + rng.normal(0, 0.01, ant.shape)
    ti = np.arange(0.0, 120.0, 0.01)
    true_i = np.interp(ti, t, heading)
    offset = math.radians(2.5)
    imu = true_i + offset + rng.normal(0, math.radians(0.5), ti.size)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (ti.size, 1))
    s = MappingSettings()
    track = SessionTrack.build("s", t, ant_meas, np.full(t.size, 0.014), ti, imu, quat, s, rig)
    assert abs(np.median(track.offset_rad) - offset) < math.radians(0.15)
    assert track.heading_sd_rad < math.radians(0.5)
    p = track.poses(np.array([60.0, 60.05, 200.0]), s, rig)
    assert list(p.ok) == [True, True, False]  # 200 s is past the last fix
    k = 600
    true_cam = np.array([vx[k], vy[k]]) + 0.3 * np.array([math.sin(heading[k]), -math.cos(heading[k])])
    assert np.hypot(*(p.camera_xy_m[0] - true_cam)) < 0.03
    assert abs(p.camera_yaw_rad[0] - (heading[k] - math.pi / 2)) < math.radians(0.3)


def _detections(points, frames, noise, rng, post=None):
    n = len(points)
    xy = np.asarray(points, float) + rng.normal(0, noise, (n, 2))
    view = np.tile([0.0, 1.0], (n, 1))
    view[::2] *= -1  # alternate sides of the row
    return Detections(xy, np.full(n, 0.02), np.full(n, 0.07) + rng.normal(0, 0.001, n), np.full(n, 0.9),
                      np.full(n, 0.95), np.zeros(n, bool) if post is None else np.asarray(post, bool),
                      np.asarray(frames, np.int64), view)


def test_association_fuses_each_trunk_once_and_drops_single_detections():
    rng = np.random.default_rng(1)
    trunks = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.05]])
    pts, frames = [], []
    for k, p in enumerate(trunks):
        for f in range(6):
            pts.append(p), frames.append(10 * k + f)
    pts.append([1.0, 0.0]), frames.append(12)  # a second detection of trunk 1 in one of its frames
    pts.append([5.0, 5.0]), frames.append(99)  # a false detection, seen once
    det = _detections(pts, frames, 0.015, rng, post=[False] * 12 + [True] * 6 + [False, False])
    fused, stats = fuse_detections(det, MappingSettings())
    assert len(fused) == 3 and stats.dropped_few == 1 and stats.dropped_same_frame == 1
    order = np.argsort(fused.xy_m[:, 0])
    assert np.all(np.hypot(*(fused.xy_m[order] - trunks).T) < 0.02)
    assert list(fused.observations[order]) == [6, 6, 6]
    assert list(fused.is_post[order]) == [False, False, True]
    assert np.all(fused.sides == 2) and np.all(np.abs(fused.width_m - 0.07) < 0.002)


def test_rows_are_numbered_across_the_direction_and_ids_along_it():
    ang = math.radians(58.0)
    d = np.array([math.cos(ang), math.sin(ang)])
    n = np.array([-d[1], d[0]])
    pts, true_row = [], []
    for r in range(4):
        for k in range(15):
            pts.append(k * 1.0 * d + r * 2.6 * n)
            true_row.append(r)
    pts = np.array(pts) + np.random.default_rng(2).normal(0, 0.04, (len(pts), 2))
    direction = row_direction(pts)
    assert abs(abs(direction @ d) - 1.0) < 1e-3
    rows, off = assign_rows(pts, direction, 1.0, 96)
    assert list(rows) == [96 + r for r in true_row] and np.all(np.abs(off) < 0.2)
    ids = row_ids(pts, rows, direction)
    assert ids[0] == 96001 and ids[14] == 96015 and len(set(ids.tolist())) == len(ids)


def test_compare_counts_duplicates_as_spurious_and_misses_in_the_area():
    truth = small_truth()
    objs = list(truth.objects)
    dup = objs[3]
    from dataclasses import replace

    built = type(truth).from_objects(objs[1:] + [replace(dup, id=99999, lon_deg=dup.lon_deg + 2e-7)],
                                     name="b", frame=truth.frame)
    c = compare_maps(built, truth)
    assert c["spurious"] == 1 and c["spurious_entry_ids"] == [99999]
    first_is_tree = objs[0].kind == "tree"
    assert c["trees_found"] == int((~truth.is_post).sum()) - int(first_is_tree)
    area = np.zeros(len(truth), bool)
    area[:5] = True
    c2 = compare_maps(built, truth, area)
    assert c2["trees_in_area"] == int((~truth.is_post[:5]).sum())


def test_eval_localizes_on_another_map_while_the_world_comes_from_the_truth(tmp_path, capsys):
    from dataclasses import replace

    from seetree_appliance.orchard.frames import MapFrame
    from seetree_appliance.orchard.model import OrchardMap

    truth = small_truth()
    save_map(truth, tmp_path / "truth.geojson")
    # A "built" map of the same trunks with its own ids and its own frame origin (other metres):
    # localizing in it must give exactly the trials of localizing in the truth itself.
    lon, lat = truth.objects[0].lon_deg, truth.objects[0].lat_deg
    built = OrchardMap.from_objects([replace(o, id=k + 1) for k, o in enumerate(truth.objects)], name="built",
                                    frame=MapFrame.utm(lon + 1e-3, lat + 1e-3))
    save_map(built, tmp_path / "built.geojson")
    results = {}
    for name in ("truth", "built"):
        out = tmp_path / f"eval_{name}.json"
        assert main(["eval", "--map", str(tmp_path / f"{name}.geojson"), "--world-map", str(tmp_path / "truth.geojson"),
                     "--starts", "1", "--trials", "2", "--turns", "0", "--traversals", "1", "--odometry", "wheel_imu",
                     "--scenarios", "in_row_100", "--workers", "1", "--json", str(out)]) == 0
        results[name] = json.loads(out.read_text())
    assert results["built"]["world_map"] == str(tmp_path / "truth.geojson")
    assert results["built"]["results"] == results["truth"]["results"]
    assert results["built"]["results"][0]["trials"] == 2 and results["built"]["results"][0]["accuracy"] > 0.5
    assert "world simulated from" in capsys.readouterr().out
    assert main(["eval", "--map", "m.json", "--world-map", "t.geojson", "--cached", "d", "--regimen", "r.csv"]) == 2
    assert "--world-map applies to simulated drives" in capsys.readouterr().err
