"""The MCAP recorder and its reader: bit-exact round trips, segments, quota, crashes, disk faults.

Samples are built directly (64x48 frames); synchronisation is by Recorder.flush() / events and
pipes, never by sleeping.
"""

from __future__ import annotations

import errno
import io
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from seetree_appliance.errors import ConfigError, DataError
from seetree_appliance.localization.params import StartArea
from seetree_appliance.runtime.events import FilterEvent, TrunkObservations
from seetree_appliance.runtime.recorder import (
    Recorder,
    RecordingSettings,
    recover_segment,
)
from seetree_appliance.runtime.recording_reader import (
    KINDS,
    SPEC_CLASSES,
    SPECS,
    list_segments,
    parse_segment_name,
    read_recording,
)
from seetree_appliance.runtime.status import (
    ApplianceStatus,
    SensorHealth,
    example_status,
)
from seetree_appliance.sensors.samples import (
    GnssFix,
    Orientation,
    RgbdFrame,
    WheelOdometry,
    frozen_array,
)

W, H = 64, 48
SRC = Path(__file__).resolve().parents[1]


# -- deterministic samples ---------------------------------------------------------------------------
def make_frame(k: int) -> RgbdFrame:
    rng = np.random.default_rng(k)
    return RgbdFrame(1000.0 + k / 15.0, None if k % 3 == 0 else 5.0 + k * 0.0667, k,
                     frozen_array(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)),
                     frozen_array(rng.integers(0, 65536, (H, W), dtype=np.uint16)), 0.001,
                     61.5 + k * 1e-9, 61.25, 31.7, 23.9)


def make_gnss(k: int) -> GnssFix:
    if k % 5 == 4:  # no fix
        return GnssFix(1000.0 + k * 0.1 + 1e-7, 3600.0 + k * 0.1, None, None, None, 0, 3, None, None, None)
    return GnssFix(1000.0 + k * 0.1 + 1e-7, 3600.0 + k * 0.1, 46.2805123 + k * 1.1e-7, -119.6801234 - k * 3e-8,
                   123.4 if k % 2 else None, 4, 14, 0.61, 0.9 + k * 1e-3, 32.0 + k / 7, 0.012, 0.014,
                   "2026-12-13" if k % 2 else None)


def make_imu(k: int) -> Orientation:
    yaw = 0.01 * k - 1.0
    return Orientation(1000.0 + k * 0.01 + 3e-9, None if k % 4 == 0 else k * 0.01,
                       (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)), yaw, yaw + 0.1 / 3,
                       None if k % 2 else 0.0523, k % 4)


def make_wheel(k: int) -> WheelOdometry:
    return WheelOdometry(1000.0 + k * 0.02 + 1e-9, None if k % 2 else k * 0.02, 0.9 - k * 1e-4, -0.01 * k / 3)


def make_status(k: int) -> ApplianceStatus:
    if k % 4 == 0:
        return example_status(k + 1, state="localizing", converged=False, row=None, tree_id=None, x_m=None,
                              lat_deg=None, lon_deg=None, message="localizing: waiting for trunks",
                              particles_xyh=((1.0, 2.0, 0.5), (1.1, 2.2, math.pi / 3)))
    return example_status(k + 1, x_m=105.2 + k / 3, y_m=48.7 - k / 7, frame_number=100 + k,
                          sensors=(SensorHealth("camera", "running", 15.0, None, 0, k, True),
                                   SensorHealth("gnss", "reconnecting", 0.0, 3.5, 2, 0, False)))


def make_trunks(k: int) -> TrunkObservations:
    n = k % 3  # frames with none, one and two trunks
    xy = np.column_stack([np.linspace(-0.5, 0.5, n) + k, np.full(n, -1.25)])
    return TrunkObservations(100.0 + k / 15, 100 + k, xy, np.full(n, 0.071 + k / 1000), np.arange(n) == 1,
                             math.nan if k % 2 else 0.0312, 21.5)


def stream(n_frames: int = 12):
    """Interleaved samples like the sensor threads deliver: per frame, 1 GNSS, 6 IMU, 3 wheel, 1 status,
    the frame's trunk observations; a filter event at the first."""
    items = []
    for k in range(n_frames):
        if k == 0:
            items.append(FilterEvent.initialize(100.0, 100, "before_frame", StartArea(105.0, 48.0, 10.0, 10.0, 0.3),
                                                seed=2**63 - 1, n_particles=None, reason="first GNSS fix",
                                                source="gnss", is_global=False))
        items.append(make_trunks(k))
        items.append(make_frame(k))
        items.append(make_gnss(k))
        items.extend(make_imu(6 * k + j) for j in range(6))
        items.extend(make_wheel(3 * k + j) for j in range(3))
        items.append(make_status(k))
    return items


def same(a, b) -> bool:
    """Bit-exact equality: same type, every field equal (arrays: dtype, shape, bytes; floats: bits)."""
    if type(a) is not type(b):
        return False
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not (isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape
                    and x.tobytes() == y.tobytes()):
                return False
        elif not _same_value(x, y):
            return False
    return True


def _same_value(x, y) -> bool:
    if type(x) is not type(y):
        return False
    if isinstance(x, float):
        return struct.pack("<d", x) == struct.pack("<d", y)
    if isinstance(x, tuple):
        return len(x) == len(y) and all(_same_value(p, q) for p, q in zip(x, y))
    if hasattr(x, "__dataclass_fields__"):
        return same(x, y)
    return x == y


def settings(**kw) -> RecordingSettings:
    base = {"segment_mb": 0.1, "max_total_mb": 100.0, "min_free_mb": 0.0, "frame_queue": 256,
            "data_queue": 100_000, "chunk_kb": 16, "retry_s": 0.02, "retry_max_s": 0.05}
    base.update(kw)
    return RecordingSettings(**base)


def record_all(rec: Recorder, items) -> None:
    for it in items:
        rec.record(it)
    assert rec.flush(10.0)


class FaultyFile(io.RawIOBase):
    """A segment file whose writes fail with `errno_` while `fault.full` is set, or block while
    `fault.blocked` is clear and `fault.gate` is on."""

    def __init__(self, path: Path, fault: Fault) -> None:
        self._f = open(path, "xb", buffering=0)
        self.fault = fault

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        if self.fault.gate:
            self.fault.in_write.set()
            self.fault.release.wait(10)
        if self.fault.full:
            self.fault.failures += 1
            raise OSError(self.fault.errno, os.strerror(self.fault.errno))
        if self.fault.budget is not None:
            if self.fault.budget < len(data):
                n = max(0, self.fault.budget)
                if n:
                    self._f.write(bytes(memoryview(data)[:n]))
                self.fault.budget = 0
                self.fault.full = True
                self.fault.failures += 1
                raise OSError(self.fault.errno, os.strerror(self.fault.errno))
            self.fault.budget -= len(data)
        return self._f.write(data)

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        self._f.close()
        super().close()


class Fault:
    def __init__(self, errno_: int = errno.ENOSPC, budget: int | None = None) -> None:
        self.errno = errno_
        self.budget = budget
        self.full = False
        self.failures = 0
        self.gate = False
        self.in_write = threading.Event()
        self.release = threading.Event()
        self.opens = 0
        self.opened = threading.Event()

    def opener(self, path: Path):
        self.opens += 1
        self.opened.set()
        if self.full and self.errno in (errno.EROFS, errno.EACCES):
            raise OSError(self.errno, os.strerror(self.errno), str(path))
        return FaultyFile(path, self)


# -- settings --------------------------------------------------------------------------------------------
def test_settings_defaults_and_validation():
    s = RecordingSettings()
    assert s.segment_s == 60.0 and s.compression == "zstd" and s.max_total_mb >= 2 * s.segment_mb
    with pytest.raises(ConfigError, match=r"section \[recording\], key 'compression'"):
        RecordingSettings(compression="bz2")
    with pytest.raises(ConfigError, match="key 'max_total_mb'.*twice segment_mb"):
        RecordingSettings.from_mapping({"segment_mb": 100, "max_total_mb": 150}, "appliance.toml")
    with pytest.raises(ConfigError, match="config file appliance.toml, section \\[recording\\], key 'segmnt_s'"):
        RecordingSettings.from_mapping({"segmnt_s": 10}, "appliance.toml")
    with pytest.raises(ConfigError, match="key 'flush_s'"):
        RecordingSettings.from_mapping({"flush_s": 0.0}, "appliance.toml")
    assert RecordingSettings.from_mapping({"segment_s": 30}).segment_s == 30.0


def test_format_covers_every_field_of_the_samples():
    """A new field in samples.py / status.py must be added to the recording format (SPECS)."""
    for typename, spec in SPECS.items():
        cls = SPEC_CLASSES[typename]
        names = {f.name for f in fields(cls)} - ({"rgb", "depth_mm"} if cls is RgbdFrame else set())
        assert {n for n, _ in spec} == names, typename


# -- round trip -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_round_trip_bit_exact_with_our_reader_and_the_mcap_library(tmp_path, compression):
    items = stream(12)
    rec = Recorder(tmp_path, settings(compression=compression)).start()
    record_all(rec, items)
    t0 = time.monotonic()
    assert rec.close()
    assert time.monotonic() - t0 < 1.0
    st = rec.stats()
    assert st["state"] == "stopped" and st["drops"] == 0 and st["errors"] == 0
    assert st["messages"] == {"rgbd": 12, "gnss": 12, "imu": 72, "odometry": 36, "status": 12, "trunks": 12,
                              "filter": 1}
    segs = list_segments(tmp_path)
    assert len(segs) >= 2 and not any(s.partial for s in segs)  # 12 frames of 15 KB > 0.1 MiB: rotated

    reader = read_recording(tmp_path)
    records = list(reader.records())
    got = [r.value for r in records]
    assert len(got) == len(items)
    assert all(same(a, b) for a, b in zip(items, got))
    assert [r.kind for r in records].count("rgbd") == 12
    times = [r.log_time_ns for r in records]
    assert times == sorted(times)
    assert all(r.session == rec.session for r in records)
    rep = reader.report()
    assert rep["complete"] and rep["cut_bytes"] == 0 and rep["problems"] == []
    assert all(v.flags.writeable is False for v in got[0].__dict__.values() if isinstance(v, np.ndarray))

    # The plain mcap library (indexed reader, summary, footer) and the ROS 2 decoder Foxglove-style
    # tools use read every closed segment and decode every message from the embedded schemas.
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n_frames = 0
    topics = set()
    for seg in segs:
        with open(seg.path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            assert summary is not None and summary.statistics.message_count > 0
            assert reader.get_header().profile == "ros2"
            for schema, channel, message, decoded in reader.iter_decoded_messages():
                topics.add(channel.topic)
                assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
                if channel.topic == "/camera/color/image_raw":
                    assert decoded.encoding == "rgb8" and (decoded.width, decoded.height) == (W, H)
                    assert bytes(decoded.data) == items[[i for i, x in enumerate(items)
                                                         if isinstance(x, RgbdFrame)][n_frames]].rgb.tobytes()
                    n_frames += 1
                if channel.topic == "/gnss/fix" and decoded.status.status >= 0:
                    assert decoded.latitude == pytest.approx(46.28, abs=0.01)
    assert n_frames == 12
    assert {"/camera/color/image_raw", "/camera/depth/image_raw", "/camera/color/camera_info", "/seetree/camera/frame",
            "/seetree/gnss", "/gnss/fix", "/seetree/imu", "/seetree/wheel", "/seetree/status",
            "/seetree/estimate/fix"} <= topics


def test_reader_filters_kinds_and_reads_one_file(tmp_path):
    items = stream(4)
    rec = Recorder(tmp_path, settings(segment_mb=10.0)).start()
    record_all(rec, items)
    rec.close()
    (seg,) = list_segments(tmp_path)
    gnss = list(read_recording(seg.path, kinds=["gnss"]))
    assert len(gnss) == 4 and all(same(a, b) for a, b in zip([x for x in items if isinstance(x, GnssFix)], gnss))
    with pytest.raises(DataError, match="unknown kind"):
        read_recording(seg.path, kinds=["lidar"])
    assert set(KINDS) == {"rgbd", "gnss", "imu", "odometry", "status", "trunks", "filter"}
    assert read_recording(tmp_path).sessions() == [rec.session]


def test_not_a_recording_is_a_clear_data_error(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        read_recording(tmp_path / "missing")
    with pytest.raises(DataError, match="no recording segments"):
        read_recording(tmp_path)
    junk = tmp_path / "notes.mcap"
    junk.write_text("hello, not an MCAP file\n")
    with pytest.raises(DataError, match="not an MCAP file"):
        list(read_recording(junk))
    # a valid MCAP file that some other tool wrote
    from mcap.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(DataError, match="not a seetree recording"):
        list(read_recording(other))


# -- segments and quota ------------------------------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.ns = 5_000_000_000_000

    def __call__(self) -> int:
        return self.ns


def test_segments_rotate_on_time_and_are_named_by_utc_start_and_sequence(tmp_path):
    clock = FakeClock()
    wall = 1_797_000_000_000_000_000  # 2026-12-11T14:40:00Z
    rec = Recorder(tmp_path, settings(segment_s=10.0, segment_mb=50.0, flush_s=60.0, sync_s=60.0),
                   clock_ns=clock, wall_ns=lambda: wall).start()
    for k in range(5):
        rec.record(make_gnss(k))
        assert rec.flush()
        clock.ns += 6_000_000_000  # 6 s per sample: a new segment every second sample
    rec.close()
    segs = list_segments(tmp_path)
    assert [s.seq for s in segs] == [1, 2, 3]
    assert [s.start_utc for s in segs] == ["20261211T144000Z", "20261211T144012Z", "20261211T144024Z"]
    assert segs[0].path.name == "seetree-000001-20261211T144000Z.mcap"
    assert [len(list(read_recording(s.path))) for s in segs] == [2, 2, 1]
    assert parse_segment_name(segs[0].path.name).seq == 1
    assert sum(1 for _ in read_recording(tmp_path)) == 5
    # a restart continues the numbering
    rec2 = Recorder(tmp_path, settings()).start()
    record_all(rec2, [make_gnss(9)])
    rec2.close()
    assert list_segments(tmp_path)[-1].seq == 4
    assert len(read_recording(tmp_path).sessions()) == 2


def test_quota_deletes_the_oldest_segments_first(tmp_path):
    quota_mb = 0.35
    rec = Recorder(tmp_path, settings(segment_mb=0.1, max_total_mb=quota_mb)).start()
    record_all(rec, stream(60))  # ~1.2 MB of frames: many times the quota
    rec.close()
    st = rec.stats()
    segs = list_segments(tmp_path)
    total = sum(s.path.stat().st_size for s in segs)
    assert st["deleted_segments"] > 0
    assert total <= quota_mb * (1 << 20)
    seqs = [s.seq for s in segs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # what is left is the newest, contiguous
    assert seqs[0] == st["deleted_segments"] + 1  # the deleted ones were the oldest
    assert st["segments_on_disk"] == len(segs) and st["bytes_on_disk"] == total
    # what is left still reads, ends with the last samples recorded
    got = list(read_recording(tmp_path))
    assert same(got[-1], stream(60)[-1])


# -- crashes ---------------------------------------------------------------------------------------------------
CHILD = r"""
import sys
sys.path.insert(0, {src!r})
sys.path.insert(0, {tests!r})
from pathlib import Path
from seetree_appliance.runtime.recorder import Recorder
from test_runtime_recorder import settings, stream
rec = Recorder(Path({dir!r}), settings(segment_mb=0.1, flush_s=60.0)).start()
items = stream(400)
for n, it in enumerate(items, 1):
    rec.record(it)
    if n % 25 == 0:
        assert rec.flush(10)
        print(rec.stats()["segments_written"], n, flush=True)
print("done", flush=True)
"""


def test_kill_9_leaves_closed_segments_complete_and_the_open_one_readable(tmp_path):
    code = CHILD.format(src=str(SRC), tests=str(SRC / "tests"), dir=str(tmp_path))
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    flushed = 0
    try:
        for line in child.stdout:
            assert line != "done\n", "the child finished before it was killed"
            segments, n = (int(x) for x in line.split())
            if segments >= 3:
                flushed = n
                child.send_signal(signal.SIGKILL)
                break
    finally:
        child.kill()
        child.wait(10)
    assert child.returncode == -signal.SIGKILL
    segs = list_segments(tmp_path)
    closed = [s for s in segs if not s.partial]
    assert len(closed) >= 3 and segs[-1].partial

    from mcap.reader import make_reader

    for s in closed:  # the mcap library's indexed reader needs the footer: every closed one has it
        with open(s.path, "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count > 0
    reader = read_recording(tmp_path)
    got = list(reader)
    rep = reader.report()
    assert not rep["complete"] and rep["segments"][-1]["complete"] is False
    assert all(r["complete"] for r in rep["segments"][:-1])
    items = stream(400)
    assert len(got) >= flushed  # everything flushed before the kill is there
    assert all(same(a, b) for a, b in zip(items, got))

    # the next start turns the leftover .part into a closed .mcap with the same messages
    rec = Recorder(tmp_path, settings()).start()
    assert rec.wait_ready()
    rec.close()
    assert rec.stats()["recovered_segments"] == 1
    assert not any(s.partial for s in list_segments(tmp_path))
    again = list(read_recording(tmp_path))
    assert len(again) == len(got) and all(same(a, b) for a, b in zip(got, again))


def test_a_segment_cut_anywhere_reads_up_to_its_last_complete_chunk(tmp_path):
    items = stream(6)
    rec = Recorder(tmp_path, settings(segment_mb=10.0, chunk_kb=8)).start()
    record_all(rec, items)
    rec.close()
    (seg,) = list_segments(tmp_path)
    data = seg.path.read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    counts = []
    for frac in np.linspace(0.0, 0.999, 37):
        n = int(len(data) * frac)
        p = cut / seg.path.name.replace(".mcap", ".mcap.part")
        p.write_bytes(data[:n])
        reader = read_recording(p)
        got = list(reader)
        rep = reader.report()
        assert not rep["complete"] and rep["cut_bytes"] == len(data[:n]) - rep["segments"][0]["read_bytes"]
        assert all(same(a, b) for a, b in zip(items, got))  # a prefix, bit-exact
        counts.append(len(got))
    assert counts == sorted(counts) and counts[-1] > 0 and counts[0] == 0
    # power loss: the tail of the file is zeros instead of data
    p.write_bytes(data[: len(data) // 2] + bytes(4096))
    reader = read_recording(p)
    got = list(reader)
    assert "damaged or unwritten" in reader.report()["problems"][0] or "cut" in reader.report()["problems"][0]
    assert all(same(a, b) for a, b in zip(items, got))
    # recover_segment keeps exactly what reads
    fixed = recover_segment(p)
    assert fixed is not None and fixed.name.endswith(".mcap") and not p.exists()
    again = read_recording(fixed)
    assert [type(x) for x in again] == [type(x) for x in got] and again.report()["complete"]


# -- disk faults ------------------------------------------------------------------------------------------------
def test_disk_full_degrades_with_a_clear_message_keeps_earlier_segments_and_recovers(tmp_path):
    fault = Fault(errno.ENOSPC)
    rec = Recorder(tmp_path, settings(segment_mb=0.1), opener=fault.opener).start()
    items = stream(40)
    first = items[:11 * 16]  # 16 frames of 15 KB: two closed segments of 0.1 MiB
    record_all(rec, first)
    assert rec.stats()["segments_written"] >= 2
    closed_before = [s for s in list_segments(tmp_path) if not s.partial]
    sizes = {s.path: s.path.stat().st_size for s in closed_before}

    fault.budget = 20_000  # the disk fills up while the next segment is being written
    record_all(rec, items[176:330])
    st = rec.stats()
    assert st["state"] == "degraded"
    assert "disk full" in st["message"] and "earlier segments are intact" in st["message"]
    assert st["last_error"] == st["message"] and st["errors"] >= 1
    brief = rec.brief_stats()
    assert brief["state"] == "degraded" and brief["last_error"].startswith("disk full") and brief["drops"] > 0
    from seetree_appliance.runtime.logs import format_stats_line, parse_stats_line

    line = format_stats_line({"recorder": brief})
    assert parse_stats_line(line)["recorder.last_error"] == brief["last_error"]
    assert sum(st["dropped_degraded"].values()) > 0 and st["drops"] > 0
    for p, size in sizes.items():  # nothing closed was touched
        assert p.exists() and p.stat().st_size == size
    reader = read_recording(tmp_path)
    got = list(reader)
    assert all(same(a, b) for a, b in zip(items, got)) and len(got) >= 176

    # space comes back: the recorder retries (with backoff) and records again
    fault.opened.clear()
    fault.full = False
    fault.budget = None
    assert fault.opened.wait(5)
    record_all(rec, items[330:])
    assert rec.stats()["state"] == "recording"
    rec.close()
    st = rec.stats()
    assert st["state"] == "stopped" and st["recovered_segments"] == 1  # the .part the failure left
    assert not any(s.partial for s in list_segments(tmp_path))
    tail = list(read_recording(tmp_path))
    assert same(tail[-1], items[-1])


def test_read_only_directory_is_a_clear_degraded_state_at_start(tmp_path):
    fault = Fault(errno.EROFS)
    fault.full = True
    rec = Recorder(tmp_path, settings(), opener=fault.opener).start()
    assert rec.wait_ready()
    rec.record(make_gnss(0))
    assert rec.flush()
    st = rec.stats()
    assert st["state"] == "degraded"
    assert "read-only file system" in st["message"] and "remount" in st["message"]
    assert st["dropped_degraded"]["gnss"] == 1
    assert fault.opens >= 1
    t0 = time.monotonic()
    assert rec.close()
    assert time.monotonic() - t0 < 1.0
    assert rec.stats()["state"] == "stopped" and "read-only" in rec.stats()["message"]


def test_permission_denied_and_unwritable_directory(tmp_path):
    fault = Fault(errno.EACCES)
    fault.full = True
    rec = Recorder(tmp_path, settings(), opener=fault.opener).start()
    assert rec.wait_ready()
    assert "permission denied" in rec.stats()["message"] and "write access" in rec.stats()["message"]
    rec.close()
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    rec = Recorder(blocker / "recordings", settings()).start()  # mkdir under a file fails
    assert rec.wait_ready()
    assert rec.stats()["state"] == "degraded" and "recordings" in rec.stats()["message"]
    rec.close()


def test_an_injected_disk_fault_counts_every_message_that_never_reached_the_disk(tmp_path):
    """inject_disk_fault (the fault suite's full disk): the open chunk's messages are lost with the
    failed write, and counted as not recorded; everything is either on disk or counted."""
    opened = threading.Event()

    def opener(path: Path):
        opened.set()
        return open(path, "xb", buffering=0)

    rec = Recorder(tmp_path, settings(chunk_kb=64, retry_s=0.05, retry_max_s=0.1), opener=opener).start()
    items = stream(30)
    record_all(rec, items[:120])
    rec.inject_disk_fault(errno.ENOSPC)
    for it in items[120:240]:
        rec.record(it)
    assert rec.flush(10.0)
    st = rec.stats()
    assert st["state"] == "degraded" and st["errors"] >= 1 and "disk" in st["message"]
    assert sum(st["dropped_degraded"].values()) > 0
    opened.clear()
    rec.inject_disk_fault(None)  # the disk works again: the retry opens a new segment
    assert opened.wait(5.0)
    for it in items[240:]:
        rec.record(it)
    assert rec.flush(10.0) and rec.stats()["state"] == "recording"
    assert rec.close()
    st = rec.stats()
    got = list(read_recording(tmp_path))
    assert len(got) == sum(st["messages"].values())
    assert sum(st["messages"].values()) + sum(st["dropped_degraded"].values()) == len(items)
    assert all(same(a, b) for a, b in zip(items[:120], got))  # what was written before is all there
    assert st["recovered_segments"] == 1 and not any(s.partial for s in list_segments(tmp_path))


def test_low_free_space_pauses_before_the_disk_is_full(tmp_path):
    free = {"bytes": 10 << 30}
    rec = Recorder(tmp_path, settings(min_free_mb=100.0), free_bytes=lambda d: free["bytes"]).start()
    record_all(rec, stream(3))
    free["bytes"] = 50 << 20
    record_all(rec, stream(20)[33:])  # a flush checks free space
    st = rec.stats()
    assert st["state"] == "degraded" and "disk nearly full" in st["message"] and "50 MiB free" in st["message"]
    assert not any(s.partial for s in list_segments(tmp_path))  # the open segment was closed cleanly
    rec.close()


# -- queues ---------------------------------------------------------------------------------------------------------
def test_full_queues_drop_the_oldest_and_count_per_kind(tmp_path):
    fault = Fault()
    rec = Recorder(tmp_path, settings(frame_queue=2, data_queue=16, chunk_kb=4), opener=fault.opener).start()
    assert rec.wait_ready()
    fault.gate = True  # the next write blocks: the disk stalls
    rec.record(make_frame(0))  # 15 KB > one 4 KB chunk: the writer blocks writing it
    assert fault.in_write.wait(5)
    t0 = time.monotonic()
    for k in range(1, 6):
        rec.record(make_frame(k))
    for k in range(20):
        rec.record(make_gnss(k))
    assert time.monotonic() - t0 < 0.5  # record() never blocks the caller
    st = rec.stats()
    assert st["dropped"]["rgbd"] == 3 and st["dropped"]["gnss"] == 4 and st["drops"] == 7
    fault.gate = False
    fault.release.set()
    assert rec.flush()
    rec.close()
    got = list(read_recording(tmp_path))
    frames = [x.frame_number for x in got if isinstance(x, RgbdFrame)]
    assert frames == [0, 4, 5]  # 1, 2, 3 were the oldest when the queue was full
    gnss = [x for x in got if isinstance(x, GnssFix)]
    assert len(gnss) == 16 and same(gnss[0], make_gnss(4))


def test_frame_stride_and_unknown_items(tmp_path):
    rec = Recorder(tmp_path, settings(frame_stride=3)).start()
    record_all(rec, [make_frame(k) for k in range(7)] + ["not a sample"])
    rec.close()
    st = rec.stats()
    assert st["messages"]["rgbd"] == 3 and st["skipped_frames"] == 4 and st["rejected"] == 1
    assert [f.frame_number for f in read_recording(tmp_path)] == [0, 3, 6]


def test_close_is_idempotent_bounded_and_works_unstarted(tmp_path):
    rec = Recorder(tmp_path / "a", settings())
    assert rec.close() and rec.close()
    rec = Recorder(tmp_path / "b", settings()).start()
    for it in stream(20):
        rec.record(it)
    t0 = time.monotonic()
    assert rec.close(timeout_s=1.0)
    assert time.monotonic() - t0 < 1.0
    assert rec.close() is True
    rec.record(make_gnss(0))  # after close: ignored
    assert not any(s.partial for s in list_segments(tmp_path / "b"))
    off = Recorder(tmp_path / "c", settings(enabled=False)).start()
    assert off.stats()["state"] == "disabled" and not (tmp_path / "c").exists()
    assert off.close()


def test_attach_to_sensor_threads_and_the_status_hub(tmp_path):
    from seetree_appliance.runtime.status import StatusHub

    class FakeThread:
        def __init__(self):
            self.listeners = []

        def add_listener(self, cb):
            self.listeners.append(cb)

    t, hub = FakeThread(), StatusHub()
    rec = Recorder(tmp_path, settings()).start().attach([t], hub)
    t.listeners[0](make_imu(1))
    hub.publish(make_status(1))
    assert rec.flush()
    rec.close()
    hub.publish(make_status(2))  # unsubscribed on close
    assert hub.subscriber_errors == 0
    got = list(read_recording(tmp_path))
    assert len(got) == 2 and same(got[0], make_imu(1)) and same(got[1], make_status(1))


# -- properties and shutdown ---------------------------------------------------------------------------------
def test_any_float_and_none_round_trips_bit_exactly(tmp_path):
    from hypothesis import HealthCheck, given
    from hypothesis import settings as hsettings
    from hypothesis import strategies as st

    from seetree_appliance.runtime.recording_reader import from_msg, to_msg, typestore

    floats = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True, width=64)
    opt = st.none() | floats
    ints = st.integers(-(2**63), 2**63 - 1)
    text = st.none() | st.text(max_size=20)
    fixes = st.builds(GnssFix, floats, opt, opt, opt, opt, ints, ints, opt, opt, opt, opt, opt, text)
    ts = typestore()

    @hsettings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(fixes)
    def check(fix):
        msg = to_msg("seetree_msgs/msg/GnssFix", fix)
        raw = bytes(ts.serialize_cdr(msg, "seetree_msgs/msg/GnssFix"))
        back = from_msg("seetree_msgs/msg/GnssFix", ts.deserialize_cdr(raw, "seetree_msgs/msg/GnssFix"))
        assert same(fix, back)

    check()


SIGTERM_CHILD = r"""
import signal, sys, time
sys.path.insert(0, {src!r})
sys.path.insert(0, {tests!r})
from pathlib import Path
from seetree_appliance.runtime.recorder import Recorder
from test_runtime_recorder import settings, stream
# the appliance's queue sizes; samples at about the appliance's rates (a frame every 11 items)
rec = Recorder(Path({dir!r}), settings(segment_mb=0.1, frame_queue=8, data_queue=8192)).start()

def on_term(signum, frame):
    ok = rec.close(timeout_s=3.0)
    if not ok:
        print(rec.stats(), file=sys.stderr)
    sys.exit(0 if ok else 1)

signal.signal(signal.SIGTERM, on_term)
items = stream(50)
n = 0
while True:
    rec.record(items[n % len(items)])
    n += 1
    if n == 300:
        assert rec.flush(10)
        print("recording", flush=True)
    time.sleep(0.004)  # pacing (~250 items/s), not synchronisation
"""


def test_sigterm_closes_the_recording_and_exits_0_within_5_s(tmp_path):
    code = SIGTERM_CHILD.format(src=str(SRC), tests=str(SRC / "tests"), dir=str(tmp_path))
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline() == "recording\n"
        t0 = time.monotonic()
        child.send_signal(signal.SIGTERM)
        assert child.wait(5) == 0
        assert time.monotonic() - t0 < 5.0
    finally:
        child.kill()
        child.wait(5)
    segs = list_segments(tmp_path)
    assert segs and not any(s.partial for s in segs)
    reader = read_recording(tmp_path)
    assert sum(1 for _ in reader) >= 300 and reader.report()["complete"]
    assert reader.report()["incomplete_frames"] == 0
