"""Visual odometry on a rendered row traversal (`odometry.vo_rendered`, `seetree sim vo-drift`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import ConfigError, DataError
from seetree_appliance.odometry.increments import visual_increments
from seetree_appliance.odometry.visual_params import (
    FORWARD_AXIS_IN_CAMERA,
    VisualOdometryParams,
)
from seetree_appliance.odometry.vo_rendered import (
    DRIFT_TARGET_PCT,
    RUNNING_DRIFT_FROM_M,
    forward_axis_for_mount,
    vo_drift_on_traversal,
)
from seetree_appliance.orchard.importers import load_any
from seetree_appliance.sim.config import CameraConfig, SimConfig
from seetree_appliance.sim.render import RenderConfig

DEMO_MAP = str(Path(__file__).resolve().parents[1] / "maps" / "demo_orchard.geojson")
FRAMES = 30
START_M = 20.0      # inside the row: the first metres of a traversal are headland


@pytest.fixture(scope="module")
def demo_map():
    return load_any(DEMO_MAP)


@pytest.fixture(scope="module")
def short_run(demo_map):
    result = vo_drift_on_traversal(demo_map, ("orb",), RenderConfig.from_presets("848x480", "sun"),
                                   max_frames=FRAMES, start_m=START_M, seed=0)
    return result, result.runs["orb"]


def one_clean_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.strip().splitlines() if line.startswith("seetree")]
    assert len(lines) == 1, err
    return lines[0]


def test_truth_is_the_camera_frame_rate_step_along_the_row(short_run):
    result, run = short_run
    sim = SimConfig.default()
    assert run.frames == FRAMES and result.fps == sim.camera.fps
    assert np.allclose(np.diff(run.t_s), 1.0 / sim.camera.fps)
    assert run.true_step_m[0] == 0.0
    nominal = sim.trajectory.speed_mps / sim.camera.fps          # 4 cm per frame
    assert np.all(np.abs(run.true_step_m[1:] - nominal) < 0.25 * nominal)
    assert result.start_m == pytest.approx(START_M, abs=nominal)
    assert run.true_distance_m == pytest.approx(run.true_step_m.sum())


def test_summary_fields_agree_with_the_per_frame_steps(short_run):
    result, run = short_run
    bridged = visual_increments(run.t_s, run.vo_step_m, run.t_s, np.zeros(run.frames)).distance_m
    assert np.array_equal(run.bridged_step_m, bridged)
    assert run.vo_distance_m == pytest.approx(bridged.sum())
    assert run.drift_pct == pytest.approx(100 * abs(run.vo_distance_m - run.true_distance_m) / run.true_distance_m)
    assert run.status[0] == "first_frame" and len(run.status) == run.frames == len(run.inliers)
    failed = int(np.count_nonzero(~np.isfinite(run.vo_step_m[1:])))
    assert run.failures == failed == sum(run.failure_counts.values())
    running = run.running_drift_pct
    assert np.all(np.isnan(running[run.true_cumulative_m < RUNNING_DRIFT_FROM_M]))
    assert running[-1] == pytest.approx(run.drift_pct)
    assert run.worst_running_drift_pct >= run.drift_pct - 1e-9
    summary = result.summary()["runs"]["orb"]
    assert summary["meets_target"] == (summary["drift_pct"] <= DRIFT_TARGET_PCT)
    assert summary["frames"] == FRAMES and summary["failures"] == run.failures
    assert summary["median_ms"] > 0 and summary["p90_ms"] >= summary["median_ms"]
    assert run.elapsed_ms.shape == (FRAMES,) and np.all(run.elapsed_ms > 0)


def test_orb_tracks_every_frame_of_a_short_rendered_traversal(short_run):
    """VO's health on rendered frames: before the depth-step test compared neighbouring pixels
    (and before ORB's FAST threshold and SIFT's contrast threshold were lowered) every frame
    here failed with too few depths."""
    _, run = short_run
    assert run.failures == 0, run.failure_counts
    assert run.min_inliers >= 30


# The renderer once painted each canopy clump's leaves on its row's wall plane but reported the
# clump's depth up to 0.4 m nearer, so the leaves moved in the image like the wall and PnP,
# trusting the nearer depth, shrank the step (8 % short here, 7-20 % over full rows). Depth and
# colour now belong to one 3-D point (sim/render/kernels.py, the canopy height field).
def test_orb_drift_on_a_short_rendered_traversal_is_below_the_target(short_run):
    _, run = short_run
    assert run.drift_pct < DRIFT_TARGET_PCT, run.summary_line()


def test_forward_axis_follows_the_sim_camera_mount():
    assert forward_axis_for_mount(CameraConfig()) == FORWARD_AXIS_IN_CAMERA["right"]
    assert forward_axis_for_mount(CameraConfig(mount_yaw_deg=90.0)) == FORWARD_AXIS_IN_CAMERA["left"]
    assert forward_axis_for_mount(CameraConfig(mount_yaw_deg=0.0)) == (0.0, 0.0, 1.0)     # looking ahead


@pytest.mark.parametrize("kwargs, match", [
    ({"detectors": ("surf",)}, "unknown detector"),
    ({"detectors": ()}, "no detector"),
    ({"direction": 2}, "--direction"),
    ({"max_frames": 1}, "--frames"),
    ({"distance_m": 0.0}, "--distance-m"),
    ({"alley": 99}, "--alley 99"),
    ({"start_m": 1e4}, "past the end"),
])
def test_bad_arguments_are_data_errors(demo_map, kwargs, match):
    with pytest.raises(DataError, match=match):
        vo_drift_on_traversal(demo_map, **{"detectors": ("orb",), **kwargs})


@pytest.mark.parametrize("key, value", [("depth_mean_px", 13), ("depth_mean_px", 4), ("orb_fast_threshold", 0),
                                        ("sift_contrast_threshold", 0.0)])
def test_new_vo_parameters_are_checked(key, value):
    with pytest.raises(ConfigError, match=key):
        VisualOdometryParams(**{key: value})


def test_cli_prints_a_summary_per_detector_and_writes_json_and_plot(tmp_path, capsys):
    out_json, out_png = tmp_path / "vo.json", tmp_path / "vo.png"
    assert main(["sim", "vo-drift", "--map", DEMO_MAP, "--detector", "orb", "--frames", "4", "--start-m", "20",
                 "--json", str(out_json), "--plot", str(out_png)]) == 0
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("orb ")]
    assert len(lines) == 1 and "drift" in lines[0] and "ms/frame" in lines[0] and "inliers" in lines[0]
    record = json.loads(out_json.read_text())
    assert record["runs"]["orb"]["frames"] == 4 and len(record["frames"]["orb"]["vo_step_m"]) == 4
    assert record["frames"]["orb"]["vo_step_m"][0] is None          # the first frame has no step
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, needle", [
    (["--frames", "1"], "--frames must be >= 2"),
    (["--distance-m", "-1"], "--distance-m must be > 0"),
    (["--alley", "99", "--frames", "3"], "--alley 99 does not exist"),
    (["--lighting", "mixed"], "one lighting per run"),
    (["--lighting", "dusk", "--frames", "3"], "unknown lighting preset"),
    (["--map", "no/such/map.geojson"], "no such file"),
    (["--json", "no/such/dir/vo.json", "--frames", "3"], "directory does not exist"),
    (["--image-scale", "0"], "--image-scale"),
])
def test_cli_bad_arguments_give_one_clear_error(args, needle, capsys):
    assert main(["sim", "vo-drift", "--map", DEMO_MAP, *args] if "--map" not in args
                else ["sim", "vo-drift", *args]) == 2
    assert needle in one_clean_line(capsys.readouterr().err)


def test_cli_rejects_frames_with_distance(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sim", "vo-drift", "--frames", "3", "--distance-m", "1"])
    assert exc.value.code == 2
    assert "not allowed with" in capsys.readouterr().err


def test_running_drift_is_nan_until_a_metre_is_travelled(short_run):
    _, run = short_run
    first = int(np.argmax(run.true_cumulative_m >= RUNNING_DRIFT_FROM_M))
    assert first > 0 and math.isfinite(run.running_drift_pct[first])
