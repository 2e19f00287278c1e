"""tools/fault_repeats.py: repeated runs of one fault scenario (docs/reliability.md's imu_unplug figures)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from fault_repeats import main  # noqa: E402


def test_only_a_live_scenario_is_taken_and_named_when_refused():
    with pytest.raises(SystemExit, match="'process_kill_9' is not a live scenario; choose from imu_no_answer_at_start"):
        main(["--scenario", "process_kill_9"])
    with pytest.raises(SystemExit, match="'imu_unplugged' is not a live scenario"):
        main(["--scenario", "imu_unplugged"])


def test_runs_must_be_positive():
    with pytest.raises(SystemExit, match="--runs must be at least 1"):
        main(["--scenario", "imu_unplug", "--runs", "0"])
