"""tools/turn_dead_reckoning.py: the dead-reckoning figures behind docs/evaluation.md's turn misses."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from turn_dead_reckoning import dead_reckoning_error_m, detections_over_last_m, main  # noqa: E402

from seetree_appliance.evaluation.rundata import RunData  # noqa: E402
from seetree_appliance.odometry.increments import Increments  # noqa: E402


def _quarter_circle_run(distance_scale: float, heading_bias_rad_per_frame: float) -> RunData:
    """20 m along a quarter circle (radius 40/pi m) at 0.1 m per frame, a trunk every 10th frame."""
    k = 201
    t = np.arange(k) * 0.25
    s = np.arange(k) * 0.1
    r = 40.0 / np.pi
    th = s / r
    xy = np.column_stack([r * np.sin(th), r * (1 - np.cos(th))])
    dist = np.concatenate([[0.0], np.full(k - 1, 0.1 * distance_scale)])
    dh = np.concatenate([[0.0], np.full(k - 1, 0.1 / r + heading_bias_rad_per_frame)])
    inc = Increments(t, dist, dh, np.ones(k))
    counts = np.array([1 if i % 10 == 0 else 0 for i in range(k)])
    start = np.concatenate([[0], np.cumsum(counts)])
    m = int(start[-1])
    return RunData("quarter", t, xy, th, s, start, np.zeros((m, 2)), np.full(m, 0.1), np.zeros(m, bool),
                   increments={"wheel_imu": inc}, kind="turn")


def test_exact_increments_dead_reckon_onto_the_truth():
    run = _quarter_circle_run(1.0, 0.0)
    assert dead_reckoning_error_m(run, "wheel_imu", 10.0) < 1e-3
    assert dead_reckoning_error_m(run, "wheel_imu", 20.0) < 1e-3


def test_a_scale_error_shows_in_proportion_to_the_stretch_spanned():
    run = _quarter_circle_run(1.05, 0.0)
    r = 40.0 / np.pi
    for arc_m in (10.0, 20.0):  # 5 % of the chord the stretch spans
        chord_m = 2 * r * np.sin(arc_m / r / 2)
        assert dead_reckoning_error_m(run, "wheel_imu", arc_m) == pytest.approx(0.05 * chord_m, rel=0.02)


def test_trunks_seen_over_the_stretch():
    run = _quarter_circle_run(1.0, 0.0)
    assert detections_over_last_m(run, 5.0) == 5  # frames 160, 170, ..., 200 (after the start pose)
    assert detections_over_last_m(run, 20.0) == 20


def test_bad_arguments_are_refused_before_any_simulation():
    with pytest.raises(SystemExit, match="unknown odometry wheels"):
        main(["--odometry", "wheels"])
    with pytest.raises(SystemExit, match="--back-m 'ten'"):
        main(["--back-m", "ten"])
    with pytest.raises(SystemExit, match="--gnss-odometry 'doppler'"):
        main(["--gnss-odometry", "doppler"])


def test_a_heading_rate_bias_grows_faster_than_the_stretch():
    run = _quarter_circle_run(1.0, 0.001)  # 0.01 rad per metre
    e10, e20 = dead_reckoning_error_m(run, "wheel_imu", 10.0), dead_reckoning_error_m(run, "wheel_imu", 20.0)
    assert e10 == pytest.approx(0.5 * 0.01 * 10.0 ** 2, rel=0.1)  # lateral: rate * L^2 / 2
    assert e20 / e10 == pytest.approx(4.0, rel=0.1)
