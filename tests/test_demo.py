"""`seetree demo`: a simulated drive on the demo orchard, localized live, then a summary."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from seetree_appliance.cli import main
from seetree_appliance.demo import DemoOptions, run_demo

DEMO_MAP = str(Path(__file__).resolve().parents[1] / "maps" / "demo_orchard.geojson")


def test_demo_converges_near_the_truth_and_prints_the_summary(tmp_path, capsys):
    out_json = tmp_path / "demo.json"
    # 400 frames at 10 fps: 40 s of drive, long enough to converge from the 900 m2 area.
    assert main(["demo", "--map", DEMO_MAP, "--max-frames", "400", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].startswith(f"map {DEMO_MAP}") and "drive: turn alley" in lines[0]
    live = [line for line in lines if line[:7].strip().replace(".", "").isdigit()]
    # About two lines per second of drive time (40 s), plus the convergence line.
    assert 78 <= len(live) <= 83
    assert any(line.endswith("<- converged") for line in live)
    for heading in ("summary", "  drive ", "  converged    after", "  final error", "  particles", "  wall time"):
        assert any(line.startswith(heading) for line in lines), heading

    s = json.loads(out_json.read_text())
    assert s["frames"] == 400 and s["odometry"] == "wheel_imu" and s["start_area_m2"] == 900
    assert s["converged"] and s["final_converged"]
    assert s["final_error_m"] < 0.5
    assert s["mean_error_after_convergence_m"] < 0.3
    assert 0.0 < s["convergence_distance_m"] < 16.0
    assert s["particles_start"] > 100_000 and s["particles_end"] < s["particles_start"]
    assert s["final_tree_id"] == s["final_truth_tree_id"]
    # Wall time is reported, not asserted: timing belongs to benchmarks, not to tests.
    assert s["wall_time_s"] > 0.0


def test_demo_from_the_small_start_area_with_gnss_odometry(capsys):
    s = run_demo(DemoOptions(map_path=DEMO_MAP, odometry="gnss", start_area_m2=100, seed=3, max_frames=300),
                 emit=lambda line: None)
    assert s["converged"] and s["final_error_m"] < 0.5
    assert 10_000 < s["particles_start"] < 30_000  # 100 m2 at 200 particles per m2


def test_speedup_paces_to_a_multiple_of_real_time():
    now = [1000.0]
    slept = []

    def clock():
        return now[0]

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    s = run_demo(DemoOptions(map_path=DEMO_MAP, speedup=50.0, max_frames=51), emit=lambda line: None,
                 clock=clock, sleep=sleep)
    # 51 frames at 10 fps are 5 s of drive: 0.1 s at 50x, whatever the computing took.
    assert s["drive_time_s"] == pytest.approx(5.0, abs=1e-6)
    assert sum(slept) == pytest.approx(5.0 / 50.0, abs=1e-6)
    assert all(dt > 0 for dt in slept)


def test_missing_map_is_one_line_naming_the_file(tmp_path, capsys):
    missing = tmp_path / "nowhere.geojson"
    assert main(["demo", "--map", str(missing)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "no such file" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("args, words", [
    (["--odometry", "laser"], ["--odometry", "laser", "wheel_imu"]),
    (["--start-area", "400"], ["--start-area", "900", "100"]),
    (["--speedup", "0"], ["--speedup"]),
    (["--max-frames", "1"], ["--max-frames"]),
])
def test_bad_options_are_one_line_errors(args, words, capsys):
    assert main(["demo", "--map", DEMO_MAP, *args]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_bad_sim_config_names_the_file_section_and_key(tmp_path, capsys):
    cfg = tmp_path / "sim.toml"
    cfg.write_text("[camera]\nfps = -3\n")
    assert main(["demo", "--map", DEMO_MAP, "--sim-config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert str(cfg) in err and "[camera]" in err and "'fps'" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
