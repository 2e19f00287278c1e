"""The RealSense driver through SensorThread against the simulated D435 (a pyrealsense2 software device).

Real time: ~21 s of simulated driving at 848x480@15, an unplug/replug, a recording and its
playback. Waiting is done on the sample queue (`queue.get(timeout)`) and on conditions with
deadlines, never on fixed sleeps.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from seetree_appliance.errors import DeviceError
from seetree_appliance.sensors.realsense import PRESETS, RealSenseSource, camera_preset
from seetree_appliance.sensors.thread import SensorThread
from seetree_appliance.sim.realsense_device import SimulatedD435, frame_crc
from seetree_appliance.sim.render import intrinsics_preset
from tests.conftest import make_block_map

DRIVE_S = 21.0  # >= 20 s of simulated driving before the unplug
MIN_FPS = 14.0
STALL_S = 0.5
KEEP_EVERY = 100  # keep the arrays of every 100th frame for a re-rendered, bit-exact comparison


def our_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.is_alive() and (t.name.startswith(("sim-d435", "sensor:realsense"))
                                                                   or t.name.startswith("realsense"))]


def wait_until(cond, thread: SensorThread, deadline_s: float, collect: list | None = None) -> bool:
    """Wait (on the queue) until cond() holds; frames that arrive meanwhile go to `collect`."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if cond():
            return True
        frame = thread.queue.get(timeout_s=0.05)
        if frame is not None and collect is not None:
            collect.append(frame)
    return cond()


@pytest.fixture(scope="module")
def orchard_map():
    return make_block_map(rows=4, trees_per_row=60)


@pytest.fixture(scope="module")
def drive(orchard_map):
    """One long run: DRIVE_S of streaming, an unplug until the driver notices, a replug, 2 s more."""
    sim = SimulatedD435.from_map(orchard_map, seed=3, preset="848x480@15").start()
    source = RealSenseSource("848x480@15", device_factory=sim.device, stall_timeout_s=STALL_S)
    thread = SensorThread(source, queue_size=64).start()
    result = {"sim": sim, "source": source, "thread": thread}
    try:
        assert thread.wait_opened(5.0), thread.stats()
        before, kept = [], {}
        end = None
        while end is None or time.monotonic() < end:
            f = thread.queue.get(timeout_s=0.5)
            if f is None:
                continue
            if end is None:
                end = time.monotonic() + DRIVE_S
            before.append((f.frame_number, f.receipt_s, f.device_time_s, frame_crc(f.rgb), frame_crc(f.depth_mm)))
            if len(before) == 1 or f.frame_number % KEEP_EVERY == 0:
                kept[f.frame_number] = f
        result.update(before=before, kept=kept, stats_before=thread.stats())
        sim.unplug()
        t_unplug = time.monotonic()
        # the driver sees the stall, closes, and fails to reopen at least once (no camera)
        noticed = wait_until(lambda: thread.stats()["in_gap_s"] is not None and thread.stats()["errors"] >= 2,
                             thread, 5.0)
        result.update(noticed=noticed, unplugged_s=time.monotonic() - t_unplug,
                      stats_unplugged=thread.stats())
        sim.replug()
        after: list = []
        wait_until(lambda: len(after) >= 30, thread, 10.0, collect=after)
        result.update(after=after, stats_after=thread.stats())
        # the device's own faults: damaged framesets, a covered lens, a stream that stalls attached
        faulty: list = []
        sim.corrupt_next(3, "truncated")
        sim.corrupt_next(3, "garbled")
        wait_until(lambda: source.stats()["rejected"] == {"truncated": 3, "garbled": 3}, thread, 5.0, collect=faulty)
        sim.cover_lens("dark")
        wait_until(lambda: sim.faults_sent["dark"] >= 5, thread, 5.0, collect=faulty)
        sim.cover_lens("blank")
        wait_until(lambda: sim.faults_sent["blank"] >= 5, thread, 5.0, collect=faulty)
        sim.uncover_lens()
        errors = thread.stats()["errors"]
        sim.pause_frames()
        stalled = wait_until(lambda: thread.stats()["errors"] > errors, thread, 5.0, collect=faulty)
        sim.resume_frames()
        n = len(faulty)
        wait_until(lambda: len(faulty) >= n + 10, thread, 10.0, collect=faulty)
        result.update(faulty=faulty, stalled=stalled, stats_faulty=thread.stats())
        t = time.monotonic()
        result["thread_stopped"] = thread.stop(timeout_s=1.0)
        result["stop_s"] = time.monotonic() - t
        result["sim_stopped"] = sim.stop()
        result["left_threads"] = [t.name for t in our_threads()]
        yield result
    finally:
        thread.stop()
        sim.stop()


def test_twenty_seconds_of_driving_at_fourteen_fps_or_more(drive):
    frames = drive["before"]
    span = frames[-1][1] - frames[0][1]
    fps = (len(frames) - 1) / span
    assert span >= 20.0, span
    assert fps >= MIN_FPS, (fps, drive["stats_before"], drive["sim"].late_skipped)
    numbers = [f[0] for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    # the driver loses nothing the device sent (its frame queue absorbs a late reader)
    sent = {n for n in drive["sim"].sent if numbers[0] <= n <= numbers[-1]}
    assert sent == set(numbers), sorted(sent - set(numbers))
    assert drive["stats_before"]["errors"] == 0 and drive["stats_before"]["drops"] == 0
    # device time: the drive clock, one period per frame number
    dt = np.diff([f[2] for f in frames]) / np.diff(numbers)
    assert np.allclose(dt, 1.0 / 15.0, atol=1e-6)
    assert np.all(np.diff([f[1] for f in frames]) > 0)
    print(f"\ncamera: {len(frames)} frames in {span:.2f} s = {fps:.2f} fps; "
          f"skipped numbers {drive['stats_before']['driver']['skipped_frame_numbers']}, "
          f"sim late-skipped {drive['sim'].late_skipped}, render median {np.median(drive['sim'].render_ms):.1f} ms")


def test_every_frame_is_bit_exact_what_the_renderer_sent(drive):
    sim = drive["sim"]
    for number, _, device_time_s, rgb_crc, depth_crc in drive["before"]:
        sent = sim.sent[number]
        assert (rgb_crc, depth_crc) == (sent.rgb_crc, sent.depth_crc), number
        assert device_time_s == pytest.approx(sent.timestamp_ms / 1000.0, abs=1e-6)
    # and the kept frames against an independent re-render (colour RGB, depth colour-aligned, unaltered)
    assert len(drive["kept"]) >= 3
    for number, frame in drive["kept"].items():
        rgb, depth = sim.expected(number)
        assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (480, 848, 3)
        assert frame.depth_mm.dtype == np.uint16 and frame.depth_mm.shape == (480, 848)
        assert np.array_equal(frame.rgb, rgb) and np.array_equal(frame.depth_mm, depth), number
        assert 0 < np.count_nonzero(frame.depth_mm) < frame.depth_mm.size
        assert not frame.rgb.flags.writeable and not frame.depth_mm.flags.writeable
    assert drive["stats_before"]["driver"]["align"] == "registered"


def test_intrinsics_and_depth_scale_are_read_from_the_device(drive):
    preset = intrinsics_preset("848x480")
    frame = next(iter(drive["kept"].values()))
    got = (frame.fx_px, frame.fy_px, frame.cx_px, frame.cy_px)
    want = (preset.fx_px, preset.fy_px, preset.cx_px, preset.cy_px)
    assert got == pytest.approx(want, abs=1e-4)  # rs.intrinsics holds float32
    assert frame.depth_scale_m_per_unit == pytest.approx(0.001, rel=1e-6)
    info = drive["stats_before"]["driver"]["intrinsics"]
    assert (info["width_px"], info["height_px"]) == (848, 480)


def test_unplug_and_replug_are_survived_with_the_gap_reported(drive):
    assert drive["noticed"], drive["stats_unplugged"]
    assert "no frames" in drive["stats_unplugged"]["last_error"] or "no camera" in drive["stats_unplugged"]["last_error"]
    after = drive["after"]
    assert len(after) >= 30, drive["stats_after"]
    stats = drive["stats_after"]
    assert stats["opens"] == 2 and stats["state"] == "running" and stats["in_gap_s"] is None
    assert len(stats["gaps_s"]) == 1
    gap = stats["gaps_s"][0]
    assert drive["unplugged_s"] <= gap < drive["unplugged_s"] + 2.0, (gap, drive["unplugged_s"])
    # the frames after the replug are the drive's frames due then, still bit-exact
    last_before = drive["before"][-1][0]
    assert after[0].frame_number > last_before + round(drive["unplugged_s"] * 15) - 2
    for f in after:
        sent = drive["sim"].sent[f.frame_number]
        assert (frame_crc(f.rgb), frame_crc(f.depth_mm)) == (sent.rgb_crc, sent.depth_crc)
    print(f"\nunplugged {drive['unplugged_s']:.2f} s; gap reported {gap:.2f} s; errors {stats['errors']}")


def test_damaged_frames_are_rejected_a_covered_lens_is_delivered_and_a_stall_reopens(drive):
    from seetree_appliance.runtime.perception_worker import blind_reason

    sim, faulty, st = drive["sim"], drive["faulty"], drive["stats_faulty"]
    driver = st["driver"]
    assert driver["rejected"] == {"truncated": 3, "garbled": 3}, driver["rejected"]
    damaged = {n for n, f in sim.sent.items() if f.fault in ("truncated", "garbled")}
    got = {f.frame_number for f in faulty}
    assert len(damaged) == 6 and not damaged & got  # none delivered ...
    for f in faulty:  # ... and what was delivered is what was sent, covered lens or not
        sent = sim.sent[f.frame_number]
        assert (frame_crc(f.rgb), frame_crc(f.depth_mm)) == (sent.rgb_crc, sent.depth_crc)
        assert (blind_reason(f.rgb, f.depth_mm) is not None) == (sent.fault in ("dark", "blank")), sent.fault
    assert sum(sim.sent[n].fault in ("dark", "blank") for n in got) >= 10
    # attached but silent: the driver calls it a stall, reopens the same device, and frames come back
    assert drive["stalled"] and sim.paused_skipped > 0 and st["state"] == "running"
    assert faulty[-1].frame_number > max(n for n, f in sim.sent.items() if f.fault == "blank") + 10


def test_frame_problem_finds_cut_and_noisy_buffers_only():
    from seetree_appliance.sensors.realsense import frame_problem

    rng = np.random.default_rng(1)
    rgb = rng.integers(90, 100, (480, 848, 3)).astype(np.uint8)
    depth = np.full((480, 848), 2000, np.uint16)
    depth[:, :300] = 0  # holes are not damage
    assert frame_problem(rgb, depth, 0.001) is None
    assert frame_problem(np.zeros_like(rgb), np.zeros_like(depth), 0.001) is None  # black: perception's call
    cut = rgb.copy()
    cut[400:] = 0
    assert frame_problem(cut, depth, 0.001).startswith("truncated: the last 80 of 480 rows of the colour")
    short = depth.copy()
    short[300:] = 0
    assert "depth" in frame_problem(rgb, short, 0.001)
    noisy = rgb.copy()
    noisy[100:200] = rng.integers(0, 256, noisy[100:200].shape)
    assert frame_problem(noisy, depth, 0.001).startswith("garbled: 100 of 480 colour rows")
    garbled = depth.copy()
    garbled[200:260] = rng.integers(1, 65536, garbled[200:260].shape)
    assert "depth rows are noise" in frame_problem(rgb, garbled, 0.001)


def test_every_thread_stops_within_a_second(drive):
    assert drive["thread_stopped"] and drive["stop_s"] < 1.0, drive["stop_s"]
    assert drive["sim_stopped"]
    assert drive["left_threads"] == []


def test_a_missing_camera_is_a_device_error_saying_what_to_check():
    source = RealSenseSource()
    if len(rs.context().query_devices()):
        pytest.skip("a real RealSense camera is attached")
    with pytest.raises(DeviceError) as err:
        source.open(time.monotonic)
    msg = str(err.value)
    assert "no RealSense camera found" in msg
    for hint in ("USB 3", "99-realsense-libusb", "rs-enumerate-devices"):
        assert hint in msg
    # through the thread: retried with backoff, counted, and the thread still stops at once
    thread = SensorThread(RealSenseSource(device_factory=lambda: None), backoff_initial_s=0.05).start()
    end = time.monotonic() + 3.0
    while thread.stats()["errors"] < 2 and time.monotonic() < end:
        thread.queue.get(timeout_s=0.05)
    stats = thread.stats()
    assert stats["errors"] >= 2 and stats["state"] in ("opening", "reconnecting") and stats["samples"] == 0
    assert "USB 3" in stats["last_error"]
    assert thread.stop(timeout_s=1.0)


def test_a_recording_plays_back_bit_exact(orchard_map, tmp_path):
    path = tmp_path / "run.db3"
    with SimulatedD435.from_map(orchard_map, seed=5, preset="640x480@15", start_s=10.0) as sim:
        rec = SensorThread(RealSenseSource("640x480@15", device_factory=sim.device, record_to=path)).start()
        live: list = []
        wait_until(lambda: len(live) >= 30, rec, 10.0, collect=live)
        assert rec.stop(timeout_s=1.0)
    assert len(live) >= 30
    assert live[0].depth_scale_m_per_unit == pytest.approx(0.001, rel=1e-6)  # read through the recorder
    assert path.read_bytes()[:16] == b"SQLite format 3\x00"
    play_source = RealSenseSource(playback=path)
    play = SensorThread(play_source).start()
    played: list = []
    wait_until(lambda: play_source.stats()["playback_finished"], play, 20.0, collect=played)
    while (f := play.queue.get(timeout_s=0.0)) is not None:
        played.append(f)
    assert play.stop(timeout_s=1.0)
    assert play_source.stats()["playback_finished"]
    live_by_n = {f.frame_number: f for f in live}
    played_by_n = {f.frame_number: f for f in played}
    assert set(live_by_n) <= set(played_by_n), sorted(set(live_by_n) - set(played_by_n))
    for n, f in played_by_n.items():
        sent = sim.sent[n]
        assert (frame_crc(f.rgb), frame_crc(f.depth_mm)) == (sent.rgb_crc, sent.depth_crc), n
        assert f.device_time_s == pytest.approx(sent.timestamp_ms / 1000.0, abs=1e-6)
    first = played[0]
    assert first.rgb.shape == (480, 640, 3) and first.depth_mm.shape == (480, 640)
    want = intrinsics_preset("640x480")
    assert (first.fx_px, first.fy_px, first.cx_px, first.cy_px) == pytest.approx(
        (want.fx_px, want.fy_px, want.cx_px, want.cy_px), abs=1e-4)
    assert first.depth_scale_m_per_unit == pytest.approx(0.001, rel=1e-6)
    live_fps = (len(live) - 1) / (live[-1].receipt_s - live[0].receipt_s)
    print(f"\nrecorded {len(live)} frames live at {live_fps:.1f} fps, played back {len(played)} "
          f"({path.stat().st_size / 1e6:.1f} MB, {path.stat().st_size / len(played) / 1e6:.2f} MB/frame)")


def test_sdk_alignment_runs_when_asked_and_changes_only_depth_edges(orchard_map):
    with SimulatedD435.from_map(orchard_map, seed=7, preset="640x480@30") as sim:
        source = RealSenseSource("640x480@30", device_factory=sim.device, align="always")
        source.open(time.monotonic)
        try:
            frame = None
            end = time.monotonic() + 5.0
            while frame is None and time.monotonic() < end:
                frame = source.read(0.2)
        finally:
            source.close()
        assert frame is not None
        rgb, depth = sim.expected(frame.frame_number)
    assert source.stats()["align"] == "sdk"
    assert np.array_equal(frame.rgb, rgb)
    changed = np.mean(frame.depth_mm != depth)
    assert 0.0 < changed < 0.15, changed


def test_settings_are_checked():
    assert set(PRESETS) == {"848x480@15", "848x480@30", "640x480@15", "640x480@30"}
    assert camera_preset("640x480@30").fps == 30
    with pytest.raises(ValueError, match="unknown camera preset"):
        RealSenseSource("1920x1080@15")
    with pytest.raises(ValueError, match=r"\.db3"):
        RealSenseSource(record_to="run.bag")
    with pytest.raises(ValueError, match="align"):
        RealSenseSource(align="sometimes")
    with pytest.raises(DeviceError, match="no recording"):
        RealSenseSource(playback="/nonexistent/run.db3").open(time.monotonic)


def test_a_pipeline_start_that_hangs_is_abandoned_within_the_open_timeout():
    release, stopped = threading.Event(), threading.Event()

    class HangingPipeline:
        def start(self, *args):
            release.wait(5.0)
            return "profile"

        def stop(self):
            stopped.set()

    source = RealSenseSource(open_timeout_s=0.2)
    t = time.monotonic()
    with pytest.raises(DeviceError, match="did not start within"):
        source._start(HangingPipeline(), None, None)
    assert time.monotonic() - t < 1.0
    release.set()  # when start finally returns, the abandoned pipeline is stopped
    assert stopped.wait(2.0)
