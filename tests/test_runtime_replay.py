"""`seetree replay RECORDING` reproduces the logged estimates (issue #5, "Logs and recordings").

One short run of the whole appliance on the simulated devices makes the recording; the tests
replay it: exactly, with the recorded observations, with another config (which must differ),
and with a changed map (which must be refused)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import DataError
from seetree_appliance.localization.params import StartArea
from seetree_appliance.runtime.app import Appliance, filter_factory
from seetree_appliance.runtime.events import TrunkObservations
from seetree_appliance.runtime.owner import FilterOwner, Supervision
from seetree_appliance.runtime.recording_reader import read_recording
from seetree_appliance.runtime.replay import replay_recording
from seetree_appliance.runtime.status import StatusHub
from seetree_appliance.sensors.samples import Orientation, WheelOdometry
from seetree_appliance.sensors.thread import SampleQueue
from seetree_appliance.sim.runnable_config import CONFIGS, runnable_config_text

REPO = Path(__file__).resolve().parents[1]
RUN_S = 14.0
FRAME_STRIDE = 2


def _config_text(tmp: Path, map_path: Path, **replace: str) -> str:
    return runnable_config_text(CONFIGS / "laptop-sim.toml", tmp, map_path=map_path,
                                replace={"frame_stride = 5": f"frame_stride = {FRAME_STRIDE}", **replace})


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    map_copy = tmp / "orchard.geojson"
    shutil.copy(REPO / "maps/demo_orchard.geojson", map_copy)
    cfg_path = tmp / "seetree.toml"
    cfg_path.write_text(_config_text(tmp, map_copy))
    app = Appliance.from_config_file(str(cfg_path))
    app.start()
    try:
        app.wait(duration_s=RUN_S)
    finally:
        summary = app.stop()
    assert summary["recording"]["drops"] == 0
    return tmp, map_copy, summary


def test_replay_reproduces_every_logged_estimate(recording, capsys):
    tmp, _, summary = recording
    (rep,) = replay_recording(tmp / "recordings")
    assert rep.frames >= summary["frames"]  # the filter's steps, and the frames before the start
    assert rep.frames >= 0.8 * RUN_S * 15 - 60  # ~15 fps, less the start-up
    # every FRAME_STRIDE-th processed frame was recorded and went through perception again
    assert abs(rep.perception_rerun - rep.frames / FRAME_STRIDE) <= 2
    assert rep.perception_same == rep.perception_rerun
    assert rep.estimates_compared >= rep.frames - 1 and rep.events >= 1
    assert rep.position_diff_max_m <= 1e-3 and rep.mismatches == 0 and rep.reproduced, rep.first_mismatch
    # the recorded estimates include converged ones: the comparison covered real localization
    statuses = [s for s in read_recording(tmp / "recordings", kinds=["status"]) if s.converged]
    assert statuses
    out = tmp / "replay.json"
    assert main(["replay", str(tmp / "recordings"), "--observations", "recorded", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["reproduced"] and report["sessions"][0]["perception_rerun"] == 0
    assert "reproduced" in capsys.readouterr().out


def test_replay_with_another_odometry_is_not_reproduced(recording, capsys):
    tmp, map_copy, _ = recording
    other = tmp / "wheel-only.toml"
    other.write_text(_config_text(tmp, map_copy, **{'odometry = "wheel_imu"': 'odometry = "wheel"'}))
    (rep,) = replay_recording(tmp / "recordings", config_path=str(other), observations="recorded")
    assert rep.frames > 0 and rep.mismatches > 0 and not rep.reproduced
    assert rep.position_diff_max_m > 1e-3 and rep.first_mismatch.startswith("frame ")
    assert main(["replay", str(tmp / "recordings"), "--config", str(other), "--observations", "recorded"]) == 1
    assert "NOT reproduced" in capsys.readouterr().out


def test_replay_refuses_a_map_that_changed_since(recording):
    tmp, map_copy, _ = recording
    original = map_copy.read_bytes()
    try:
        map_copy.write_bytes(original.replace(b'"width_m": 0.07439', b'"width_m": 0.07539', 1))
        with pytest.raises(DataError, match=r"map .*orchard.geojson is not the one the recording was made with"):
            replay_recording(tmp / "recordings")
    finally:
        map_copy.write_bytes(original)
    with pytest.raises(DataError, match="no session 'nope'"):
        replay_recording(tmp / "recordings", session="nope")


def test_a_step_sees_only_the_samples_received_up_to_its_frame():
    """Two loops, one given each frame's samples just in time, the other every sample up front:
    the same estimates (what makes replay exact whatever the live loop's timing was)."""
    from seetree_appliance.config import loads_config
    from seetree_appliance.orchard.importers import load_any

    cfg = loads_config((REPO / "seetree_appliance/data/configs/laptop-sim.toml").read_text(), "laptop-sim.toml")
    orchard = load_any(str(REPO / "maps/demo_orchard.geojson"))
    factory = filter_factory(orchard, cfg)
    row = orchard.xy_m[:20]
    heading = math.atan2(*(row[-1] - row[0])[::-1])

    def owner() -> FilterOwner:
        sup = Supervision(cfg.startup, gnss_enabled=False, first_fix_wait_s=0.0)
        o = FilterOwner(orchard, factory, "wheel_imu", StatusHub(), SampleQueue(1), {}, lambda: {}, sup,
                        required_sensors=(), filter_seed=7)
        o._start = lambda obs: (o._initialize(StartArea(*row[2], 4.0, 4.0, heading_centre_rad=heading), "test",
                                              frame=obs) or True)
        return o

    stream = []
    for k in range(400):  # 4 s: IMU at 100 Hz, wheels at 50 Hz
        t = k / 100
        h = heading + 0.05 * math.sin(t)
        stream.append(("imu", Orientation(t, None, (0.0, 0.0, 0.0, 1.0), h, h, None, 3)))
        if k % 2 == 0:
            stream.append(("wheel", WheelOdometry(t + 0.001, None, 1.0 + 0.2 * math.sin(t), 0.0)))

    frames = [TrunkObservations(0.5 + k / 15, k, np.array([[0.3, -1.3]]), np.array([0.08]), np.array([False]),
                                math.nan, 20.0) for k in range(40)]
    late, early = owner(), owner()
    for name, s in stream:
        early.add_sample(name, s)
    got_late, got_early = [], []
    given = 0
    for f in frames:
        ahead_s = 0.04 if f.frame_number % 2 else 0.0  # some frames find samples newer than themselves
        while given < len(stream) and stream[given][1].receipt_s <= f.receipt_s + ahead_s:
            late.add_sample(*stream[given])
            given += 1
        got_late.append(late._on_frame(f))
        got_early.append(early._on_frame(f))
    assert all(a.x_m == b.x_m and a.y_m == b.y_m and a.heading_rad == b.heading_rad
               for a, b in zip(got_late, got_early))
    moved = math.hypot(got_late[-1].x_m - got_late[0].x_m, got_late[-1].y_m - got_late[0].y_m)
    assert moved > 1.0  # it did drive: ~2.6 s at ~1 m/s


def test_a_loop_that_fell_behind_skips_stale_frames_and_steps_the_newest():
    """runtime/owner.py `_consume`: frames older than OBS_STALE_S are skipped while a newer one
    waits (a backlog on a loaded CPU made the published estimate 1.25 s old); the newest is always
    stepped, and a short queue of fresh frames is stepped whole."""
    from seetree_appliance.config import loads_config
    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.runtime.owner import OBS_STALE_S

    cfg = loads_config((REPO / "seetree_appliance/data/configs/laptop-sim.toml").read_text(), "laptop-sim.toml")
    orchard = load_any(str(REPO / "maps/demo_orchard.geojson"))
    now = [0.0]
    sup = Supervision(cfg.startup, gnss_enabled=False, first_fix_wait_s=0.0)
    owner = FilterOwner(orchard, filter_factory(orchard, cfg), "wheel_imu", StatusHub(), SampleQueue(1), {},
                        lambda: {}, sup, required_sensors=(), clock=lambda: now[0])
    stepped: list[int] = []
    owner._on_frame = lambda obs: stepped.append(obs.frame_number)

    def frames(first: int, n: int) -> list:
        return [TrunkObservations((first + k) / 15, first + k, np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool),
                                  math.nan, 20.0) for k in range(n)]

    backlog = frames(0, 8)  # 0.47 s of frames, the newest just in
    now[0] = backlog[-1].receipt_s + 0.01
    owner._consume(backlog)
    fresh = [f.frame_number for f in backlog if now[0] - f.receipt_s <= OBS_STALE_S]
    assert stepped == fresh and stepped[-1] == 7 and len(stepped) < len(backlog)
    assert owner.observations_skipped == len(backlog) - len(fresh)
    stepped.clear()
    queued = frames(8, 2)  # jitter: two frames queued, both fresh
    now[0] = queued[-1].receipt_s + 0.01
    owner._consume(queued)
    assert stepped == [8, 9] and owner.observations_skipped == len(backlog) - len(fresh)
    stepped.clear()
    late = frames(10, 1)  # the only frame, however old, is stepped
    now[0] = late[0].receipt_s + 5.0
    owner._consume(late)
    assert stepped == [10]


def test_replay_truth_compares_each_frame_with_the_simulated_truth_at_its_drive_time(recording, capsys):
    """tools/replay_truth.py (docs/reliability.md): the drive is rebuilt from the recorded config,
    and each frame's estimate is compared with the truth at that frame's drive time."""
    import sys

    sys.path.insert(0, str(REPO / "tools"))
    import replay_truth

    tmp, _, _ = recording
    loaded = replay_truth.load(tmp / "recordings")
    rows = replay_truth.frame_errors(tmp / "recordings", _loaded=loaded)
    converged = [r for r in rows if r.converged]
    assert converged
    # the truth of another moment is farther from the estimates: 0.4 m a second at 0.4 m/s
    late = [r for r in replay_truth.frame_errors(tmp / "recordings", truth_offset_s=1.0, _loaded=loaded)
            if r.converged]
    assert len(late) == len(converged)
    assert float(np.median([r.error_m for r in converged])) + 0.2 < float(np.median([r.error_m for r in late]))
    shifted = replay_truth.frame_errors(tmp / "recordings", 1, _loaded=loaded)
    assert len(shifted) == len(rows) and [r.error_m for r in shifted] != [r.error_m for r in rows], (rows, shifted)
    published = replay_truth.published_errors(loaded)
    assert published and all(p.latency_s >= 0.0 for p in published)
    # the recorded estimates are the replayed ones: the same distances from their frames' truth
    by_time = {round(r.drive_time_s, 6): r.error_m for r in converged}
    matched = [(p.frame_error_m, by_time[round(p.frame_drive_time_s, 6)]) for p in published
               if round(p.frame_drive_time_s, 6) in by_time]
    assert len(matched) >= 0.9 * len(published)
    assert all(abs(a - b) < 1e-6 for a, b in matched)
    assert replay_truth.main([str(tmp / "recordings"), "--seeds", "2", "--published"]) == 0
    out = capsys.readouterr().out
    assert "seeds +0:" in out and "seeds +1000:" in out and "replays converged in the window" in out
    assert "published: " in out and "latency median" in out
    with pytest.raises(SystemExit, match="--seeds must be at least 1"):
        replay_truth.main([str(tmp / "recordings"), "--seeds", "0"])
