"""The pose checkpoint: atomic writes (fsync'ed, renamed), and a reader that never trusts a bad file."""

import errno
import json
import math
import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.localization.filter import Estimate
from seetree_appliance.runtime import checkpoint as ck
from seetree_appliance.runtime.checkpoint import (CheckpointPose, Checkpointer, CheckpointSettings,
                                                  map_identity, read_checkpoint, write_checkpoint)

from conftest import make_block_map

MAP = make_block_map(rows=3, trees_per_row=10)
NOW = 1_800_000_000.0


def _pose(x=3.0, converged=True, utc=NOW - 10.0, **kw):
    return CheckpointPose(x, 4.0, 1.0, 0.05, 0.06, 0.02, converged, 1, 1003, "wheel_imu", utc,
                          kw.get("monotonic_s"), kw.get("boot_id"))


def _est(x=3.0, y=4.0, heading=1.0, converged=True):
    return Estimate(x, y, heading, 0.05, 0.05, 0.02, converged, 1000, 1, 1003, 3.0)


def test_write_then_read_round_trips_with_fsyncs_of_file_and_directory(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    path = tmp_path / "pose.json"
    write_checkpoint(path, _pose(), MAP)
    assert synced == [False, True]  # the temp file before the rename, then the directory
    assert [p.name for p in tmp_path.iterdir()] == ["pose.json"]
    doc = json.loads(path.read_text())
    assert doc["format"] == ck.FORMAT and doc["version"] == ck.VERSION
    assert doc["map"] == map_identity(MAP) and doc["map"]["objects"] == len(MAP)
    assert {"lon_deg", "lat_deg", "row", "tree_id", "converged"} <= set(doc["pose"])
    got = read_checkpoint(path, MAP, max_age_s=60.0, now=NOW)
    assert got.ok and got.reason == ck.OK and got.age_s == pytest.approx(10.0)
    assert got.pose == _pose()


def test_a_crash_between_write_and_rename_leaves_the_old_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "pose.json"
    write_checkpoint(path, _pose(x=1.0), MAP)

    def crash(src, dst):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        write_checkpoint(path, _pose(x=2.0), MAP)
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["pose.json"]  # the temp file is gone
    assert read_checkpoint(path, MAP, 60.0, now=NOW).pose.x_m == 1.0


def test_kill_9_while_writing_leaves_a_readable_checkpoint(tmp_path):
    """A writer killed with SIGKILL at a random point, mid-loop: the file is always whole."""
    path = tmp_path / "pose.json"
    child = f"""
import sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
from conftest import make_block_map
from seetree_appliance.runtime.checkpoint import CheckpointPose, write_checkpoint
m = make_block_map(rows=3, trees_per_row=10)
i = 0
while True:
    write_checkpoint({str(path)!r}, CheckpointPose(float(i), 4.0, 1.0, 0.05, 0.06, 0.02, True, 1, 1003,
                                                  "wheel_imu", {NOW - 1.0}), m)
    i += 1
    if i in (1, 200):
        print(i, flush=True)
"""
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        assert proc.stdout.readline().strip() == "1"
        assert proc.stdout.readline().strip() == "200"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    got = read_checkpoint(path, MAP, 60.0, now=NOW)
    assert got.ok and got.pose.x_m >= 199.0
    # A temp file it may have left is not the checkpoint, and the next Checkpointer removes it.
    Checkpointer(MAP, CheckpointSettings(path=str(path)))
    assert [p.name for p in tmp_path.iterdir()] == ["pose.json"]


@pytest.mark.parametrize("damage,reason", [
    (lambda t: t[: len(t) // 2], ck.CORRUPT),           # truncated (power cut without the rename)
    (lambda t: "", ck.CORRUPT),                          # empty
    (lambda t: "\x00\xff garbage", ck.CORRUPT),
    (lambda t: "[1, 2, 3]", ck.CORRUPT),                 # JSON, not a checkpoint
    (lambda t: t.replace('"x_m": 3.0', '"x_m": "three"'), ck.CORRUPT),
    (lambda t: t.replace('"converged": true', '"converged": 1'), ck.CORRUPT),
    (lambda t: t.replace('"version": 1', '"version": 2'), ck.BAD_VERSION),
])
def test_a_damaged_file_gives_no_pose_and_the_reason(tmp_path, damage, reason, caplog):
    path = tmp_path / "pose.json"
    write_checkpoint(path, _pose(), MAP)
    path.write_bytes(damage(path.read_text()).encode("utf-8", "surrogateescape"))
    with caplog.at_level("INFO", logger="seetree.runtime.checkpoint"):
        got = read_checkpoint(path, MAP, 60.0, now=NOW)
    assert got.pose is None and got.reason == reason and got.detail
    assert reason in caplog.text


def test_binary_bytes_that_are_not_utf8(tmp_path):
    path = tmp_path / "pose.json"
    path.write_bytes(b"\xff\xfe\x00{")
    got = read_checkpoint(path, MAP, 60.0, now=NOW)
    assert got.reason == ck.CORRUPT


def test_missing_other_map_too_old_future_and_not_converged(tmp_path):
    path = tmp_path / "pose.json"
    assert read_checkpoint(path, MAP, 60.0, now=NOW).reason == ck.MISSING
    write_checkpoint(path, _pose(), MAP)
    other = make_block_map(rows=3, trees_per_row=11)
    got = read_checkpoint(path, other, 60.0, now=NOW)
    assert got.reason == ck.OTHER_MAP and "30 objects" in got.detail and "33 objects" in got.detail
    assert read_checkpoint(path, make_block_map(rows=3, trees_per_row=10), 60.0, now=NOW).ok  # same content
    got = read_checkpoint(path, MAP, 5.0, now=NOW)
    assert got.reason == ck.TOO_OLD and got.age_s == pytest.approx(10.0)
    assert read_checkpoint(path, MAP, 60.0, now=NOW - 1000.0).reason == ck.FUTURE
    write_checkpoint(path, _pose(converged=False), MAP)
    assert read_checkpoint(path, MAP, 60.0, now=NOW).reason == ck.NOT_CONVERGED


def test_the_monotonic_clock_is_used_within_one_boot(tmp_path):
    path = tmp_path / "pose.json"
    write_checkpoint(path, _pose(utc=NOW - 10.0, monotonic_s=500.0, boot_id="boot-a"), MAP)
    # The wall clock jumped a day ahead (NTP after a boot without RTC); monotonic says 20 s.
    got = read_checkpoint(path, MAP, 60.0, now=NOW + 86400.0, now_monotonic_s=520.0, boot_id="boot-a")
    assert got.ok and got.age_s == pytest.approx(20.0) and "monotonic" in got.detail
    got = read_checkpoint(path, MAP, 60.0, now=NOW + 86400.0, now_monotonic_s=520.0, boot_id="boot-b")
    assert got.reason == ck.TOO_OLD and "UTC" in got.detail


class _Clock:
    def __init__(self, t):
        self.t = t

    def __call__(self):
        return self.t


def test_checkpointer_rate_limits_and_never_writes_an_unconverged_pose(tmp_path):
    path = tmp_path / "pose.json"
    mono = _Clock(100.0)
    utc = _Clock(NOW)
    c = Checkpointer(MAP, CheckpointSettings(path=str(path), interval_s=5.0, stationary_refresh_s=60.0),
                     clock=utc, monotonic=mono)
    assert not c.offer(_est(converged=False), "wheel_imu")
    assert not path.exists()
    assert c.offer(_est(x=3.0), "wheel_imu")
    mono.t += 1.0
    assert not c.offer(_est(x=3.3), "wheel_imu")  # within interval_s (and less than move_write_m away)
    mono.t += 5.0
    assert not c.offer(_est(x=4.0, converged=False), "wheel_imu")  # never over a converged one
    assert not c.offer(_est(x=4.0), "wheel_imu", trusted=False)  # nor a pose the lost detector doubts
    assert c.offer(_est(x=4.0), "wheel_imu")
    assert read_checkpoint(path, MAP, 60.0, now=NOW).pose.x_m == 4.0
    mono.t += 10.0
    assert not c.offer(_est(x=4.02), "wheel_imu")  # standing still: only every 60 s
    mono.t += 60.0
    utc.t += 76.0
    assert c.offer(_est(x=4.02), "wheel_imu")
    assert c.writes == 3 and c.errors == 0
    got = c.read()
    assert got.ok and got.pose.odometry_source == "wheel_imu" and got.pose.monotonic_s == mono.t


def test_checkpointer_survives_a_failing_disk(tmp_path, caplog):
    c = Checkpointer(MAP, CheckpointSettings(path=str(tmp_path / "missing-dir" / "pose.json")))
    with caplog.at_level("WARNING", logger="seetree.runtime.checkpoint"):
        assert not c.offer(_est(), "wheel")
    assert c.errors == 1 and "missing-dir" in c.last_error and "not written" in caplog.text


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS, errno.EDQUOT])
def test_an_injected_disk_fault_keeps_the_last_checkpoint_and_writing_resumes(tmp_path, code):
    path = tmp_path / "pose.json"
    mono = _Clock(100.0)
    c = Checkpointer(MAP, CheckpointSettings(path=str(path), interval_s=5.0), clock=_Clock(NOW), monotonic=mono)
    assert c.offer(_est(x=3.0), "wheel_imu")
    before = path.read_bytes()
    c.inject_disk_fault(code)
    mono.t += 6.0
    assert not c.offer(_est(x=5.0), "wheel_imu")
    assert c.errors == 1 and os.strerror(code) in c.last_error
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["pose.json"]  # no temp left
    c.inject_disk_fault(None)
    mono.t += 6.0
    assert c.offer(_est(x=7.0), "wheel_imu") and read_checkpoint(path, MAP, 60.0, now=NOW).pose.x_m == 7.0


def test_settings_validation_names_the_section_and_key():
    CheckpointSettings().validate()
    with pytest.raises(ConfigError) as e:
        CheckpointSettings(interval_s=0.0).validate("appliance.toml")
    assert (e.value.section, e.value.key) == ("checkpoint", "interval_s") and "appliance.toml" in str(e.value)
    with pytest.raises(ConfigError) as e:
        CheckpointSettings(max_age_s=30.0, stationary_refresh_s=60.0).validate()
    assert e.value.key == "max_age_s"
    with pytest.raises(ConfigError) as e:
        CheckpointSettings.from_mapping({"max_age": 5}, "a.toml")
    assert e.value.key == "max_age" and "max_age_s" in str(e.value)
    with pytest.raises(ConfigError) as e:
        CheckpointSettings.from_mapping({"interval_s": "often"}, "a.toml")
    assert e.value.key == "interval_s"
    assert CheckpointSettings.from_mapping({"interval_s": 2}).interval_s == 2.0
    assert math.isclose(CheckpointSettings().max_age_s, 600.0)
