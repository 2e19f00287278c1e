"""Fault injection against the running appliance (issue #8): `pytest -m faults`.

Every device and disk scenario (`selftest/faults.py`, `selftest/disk_faults.py`) runs once, in
one appliance on its simulated devices (a few minutes on the 2-core VM: docs/reliability.md);
each test judges one scenario's result. The process, input and network scenarios have their
own tests (tests/test_faults_*.py). Below them, quick checks of the pieces the scenarios rely
on: the blind-frame test, the IMU watch and the ordering of the suite."""

from __future__ import annotations

import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import SeeTreeError
from seetree_appliance.runtime.owner import IMU_FRESH_S, IMU_FROZEN_S, ImuWatch
from seetree_appliance.runtime.perception_worker import blind_reason
from seetree_appliance.selftest import disk_faults, faults
from seetree_appliance.selftest.faults import RECOVERY_LIMIT_S, SCENARIOS, run_fault_suite

pytestmark = pytest.mark.faults

LIVE = tuple(SCENARIOS) + tuple(disk_faults.SCENARIOS)


@pytest.fixture(scope="module")
def results():
    return {r.scenario: r for r in run_fault_suite(list(LIVE), emit=print)}


@pytest.mark.parametrize("name", LIVE)
def test_each_device_and_disk_fault_is_survived_with_nothing_lost_and_localization_kept(results, name):
    r = results[name]
    assert r.survived, r.detail
    assert not r.data_lost, r.detail
    # imu_unplug was a known miss (0.506 m once in CI) until 32283e7 and a819d45 (docs/reliability.md)
    assert r.localization_kept, (r.worst_error_m, r.recovery_s, r.detail)
    assert r.recovery_s <= RECOVERY_LIMIT_S and r.worst_error_m <= 0.5, (r.worst_error_m, r.recovery_s, r.detail)


def test_the_faults_were_noticed_the_way_they_should_be(results):
    # Bridged, a wheel stall costs little: before bridging it cost 0.85 m and a restart.
    assert results["wheel_stall"].worst_error_m < 0.4
    assert "rejected by the driver {'truncated': 8, 'garbled': 8}" in results["camera_corrupt_frames"].detail
    for name in ("camera_lens_dark", "camera_lens_blank", "camera_frames_stop", "camera_unplug"):
        assert "dead-reckoned estimates" in results[name].detail, name
    for name, problem in (("gnss_frozen", "frozen"), ("gnss_jump", "jump")):
        assert f"judged {problem}; GNSS odometry dropped" in results[name].detail, name
    assert "wheel_imu in use again" in results["imu_no_answer_at_start"].detail
    unplug = results["imu_unplug"].detail
    assert "bridged" in unplug and "wheel_imu again" in unplug and "never" not in unplug, unplug
    for name in disk_faults.SCENARIOS:
        assert "checkpoint writes failed" in results[name].detail and "LOST" not in results[name].detail


def test_hold_s_lengthens_only_the_shorter_timed_faults(capsys):
    held = {sc.name: sc for sc in faults.held_at_least([SCENARIOS["imu_unplug"], SCENARIOS["camera_frames_stop"],
                                                         SCENARIOS["imu_reset"]], 8.0)}
    assert held["imu_unplug"].hold_s == 8.0 and "(held 8 s)" in held["imu_unplug"].what
    assert held["camera_frames_stop"].hold_s == 10.0  # already longer
    assert held["imu_reset"].hold_s == 0.0  # a one-off event
    assert main(["selftest", "faults", "--hold-s", "-1"]) == 2
    assert "--hold-s must be within" in capsys.readouterr().out


def test_unknown_scenarios_and_the_list(capsys):
    with pytest.raises(SeeTreeError, match="unknown fault scenario"):
        run_fault_suite(["dust_storm"])
    assert main(["selftest", "faults", "--list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in LIVE)


def test_a_scenario_that_starts_with_the_appliance_runs_first_and_gnss_ones_are_kept_apart():
    names = list(SCENARIOS)
    assert SCENARIOS["imu_no_answer_at_start"].before_start is not None and names[0] == "imu_no_answer_at_start"
    gnss_odometry = [i for i, n in enumerate(names) if SCENARIOS[n].odometry == "gnss"]
    assert len(gnss_odometry) == 3 and min(b - a for a, b in zip(gnss_odometry, gnss_odometry[1:])) >= 3
    other_gnss = [i for i, n in enumerate(names) if SCENARIOS[n].category == "gnss" and not SCENARIOS[n].odometry]
    assert min(other_gnss) > max(gnss_odometry)  # GNSS faults under wheel_imu only after the GNSS-odometry ones
    assert set(faults.all_scenarios()) >= set(LIVE)


def test_a_covered_dark_or_blank_lens_is_blind_and_a_scene_is_not():
    rng = np.random.default_rng(0)
    depth = rng.integers(500, 5000, (480, 848)).astype(np.uint16)
    depth[:200] = 0  # no depth above the trees: still half the picture
    scene = rng.integers(40, 230, (480, 848, 3)).astype(np.uint8)
    assert blind_reason(scene, depth) is None
    dark = rng.integers(0, 9, scene.shape).astype(np.uint8)
    assert "dark" in blind_reason(dark, np.zeros_like(depth))
    blank = rng.integers(222, 229, scene.shape).astype(np.uint8)
    assert "flat" in blind_reason(blank, depth)  # mud on the colour lens: no contrast, whatever the depth
    assert "depth on 0.0%" in blind_reason(scene, np.zeros_like(depth))


def test_the_imu_watch_drops_a_stuck_or_silent_imu_and_takes_it_back():
    w = ImuWatch()
    t = 0.0
    for k in range(100):  # driving at 0.4 m/s, the rotation changing: usable
        t = k * 0.01
        w.on_wheel(0.004)
        assert w.on_imu(t, (k,)) is None
    assert w.usable(0.5, t)
    stuck_at = t
    message = None
    while message is None:  # the same rotation again and again while the wheels turn
        t += 0.01
        w.on_wheel(0.004)
        message = w.on_imu(t, (99,))
    assert w.frozen and "stuck" in message and IMU_FROZEN_S <= t - stuck_at < IMU_FROZEN_S + 0.05
    assert not w.usable(t, t)
    back = t + 0.01
    assert "again" in w.on_imu(back, (100,))
    assert w.usable(back, back) and not w.usable(back - 0.05, back)  # an interval from before the return: no
    standing = ImuWatch()  # standing still, a real sensor may repeat itself: not stuck
    for k in range(300):
        standing.on_imu(k * 0.01, (1,))
    assert not standing.frozen and standing.usable(2.0, 2.99)
    assert not standing.usable(2.0, 2.99 + IMU_FRESH_S + 0.01)  # no report for longer than IMU_FRESH_S


def test_a_frame_that_breaks_perception_costs_that_frame_only():
    from types import SimpleNamespace

    from seetree_appliance.runtime.perception_worker import CameraMount, PerceptionWorker
    from seetree_appliance.sensors.thread import SampleQueue

    frames, out = SampleQueue(4), SampleQueue(4)
    worker = PerceptionWorker(frames, out, CameraMount(0.0, -0.3, -1.57), segmenter=None)
    calls = []

    def process(frame):
        calls.append(frame.frame_number)
        if frame.frame_number == 1:
            raise IndexError("a bug nobody foresaw")
        return frame.frame_number

    worker.process = process
    worker.start()
    try:
        frames.put(SimpleNamespace(frame_number=1))
        assert out.get(timeout_s=0.5) is None  # nothing for the broken frame ...
        frames.put(SimpleNamespace(frame_number=2))
        assert out.get(timeout_s=5.0) == 2  # ... and the next one goes through
        assert worker.alive and worker.rejected == {"error": 1} and worker.errors == 1
        assert "IndexError: a bug nobody foresaw" in worker.last_error and calls == [1, 2]
    finally:
        assert worker.stop()
