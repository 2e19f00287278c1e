"""Record raw sensor samples and the published estimates to MCAP segments on disk.

    recorder = Recorder("/var/lib/seetree/recordings", RecordingSettings()).start()
    camera_thread.add_listener(recorder.record)      # any SensorThread: RgbdFrame, GnssFix, ...
    unsubscribe = hub.subscribe(recorder.record)     # ApplianceStatus snapshots
    recorder.stats()                                 # plain dict: state, segments, bytes, drops, last error
    recorder.close()                                 # idempotent; returns within ~timeout_s

`record()` never blocks its caller (a sensor thread or the filter loop): it stamps the item
with the recorder's log time and appends it to one of two bounded queues, dropping the oldest
and counting the drop when full (frames: a short queue; GNSS/IMU/wheel/estimates: a long one,
so they are dropped only when the disk stalls for many seconds, and then counted per kind).
One writer thread ("recorder") encodes and writes them in log-time order.

Files (the format is defined in recording_reader.py; docs/recording.md has the layout):
`seetree-<seq>-<UTC start>.mcap.part` while a segment is open; on close the MCAP summary and
footer are written, the file is fsynced, renamed to `.mcap` and the directory fsynced, so a
`.mcap` name always means a complete file, even after a power loss. The open segment is
written chunk by chunk straight to the kernel (a chunk at least every `flush_s`, fsync every
`sync_s`): after kill -9 it reads up to its last complete chunk, and the next start turns such
a leftover `.part` into a closed `.mcap` (`recover_segment`). The quota (`max_total_mb`) deletes
the oldest segments first; disk full, read-only, permission and I/O errors put the recorder
into the `degraded` state with a message saying what to do, and it retries with backoff.
Nothing already closed is touched by a failure; messages that were in the open chunk when a
write failed never reached the disk and are counted in `dropped_degraded`, not in `messages`.
`inject_disk_fault(errno.ENOSPC)` (EROFS, EDQUOT, ...) makes every segment open, write and
fsync fail with that error until `inject_disk_fault(None)`: the fault suite's full, read-only
or over-quota disk.
"""

from __future__ import annotations

import collections
import errno
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance import __version__, tomlschema
from seetree_appliance.errors import ConfigError, DataError
from seetree_appliance.runtime.recording_reader import (
    FORMAT,
    MESSAGE_ENCODING,
    METADATA_NAME,
    PROFILE,
    ROLES,
    SCHEMA_ENCODING,
    SegmentReport,
    list_segments,
    scan_records,
    schema_data,
    segment_file_name,
    to_msg,
    typestore,
)
from seetree_appliance.runtime.events import FilterEvent, TrunkObservations
from seetree_appliance.runtime.status import ApplianceStatus
from seetree_appliance.sensors.rosbag_replay import QUALITY_TO_NAVSAT_STATUS
from seetree_appliance.sensors.samples import (
    GnssFix,
    Orientation,
    RgbdFrame,
    WheelOdometry,
)

logger = logging.getLogger("seetree.recorder")

_key = tomlschema.key
MIB = 1 << 20
SETTINGS_SOURCE = "<RecordingSettings>"
CAMERA_FRAME_ID = "camera_color_optical_frame"  # as sim/rosbag_writer.py names it
KIND_OF = {RgbdFrame: "rgbd", GnssFix: "gnss", Orientation: "imu", WheelOdometry: "odometry",
           ApplianceStatus: "status", TrunkObservations: "trunks", FilterEvent: "filter"}
COUNTED_KINDS = ("rgbd", "gnss", "imu", "odometry", "status", "trunks", "filter")
RECOVERING_SUFFIX = ".recovering"


# -- settings --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecordingSettings:
    """[recording] Raw sensor data and estimates in MCAP segments (docs/recording.md)."""

    enabled: bool = _key(True, doc="record at all")
    directory: str = _key("/var/lib/seetree/recordings", doc="where the segments go (created if missing)")
    segment_s: float = _key(60.0, unit="s", lo=1.0, hi=3600.0, doc="close a segment after this long")
    segment_mb: float = _key(512.0, unit="MiB", lo=0.01, hi=4096.0, doc="or once it is this big")
    max_total_mb: float = _key(16384.0, unit="MiB", lo=0.02, hi=1.0e8,
                               doc="quota of the directory's segments; the oldest are deleted first")
    min_free_mb: float = _key(256.0, unit="MiB", lo=0.0, hi=1.0e7,
                              doc="pause recording (degraded) when the file system has less free")
    compression: str = _key("zstd", choices=("zstd", "lz4", "none"),
                            doc="MCAP chunk compression (zstd: smaller; lz4: less CPU)")
    chunk_kb: int = _key(1024, unit="KiB", lo=4, hi=65536, doc="MCAP chunk size")
    flush_s: float = _key(1.0, unit="s", lo=0.01, hi=60.0,
                          doc="write the open chunk at least this often (what kill -9 can lose)")
    sync_s: float = _key(2.0, unit="s", lo=0.01, hi=600.0,
                         doc="fsync the open segment this often (what a power loss can lose)")
    frame_stride: int = _key(1, lo=1, hi=1000, doc="record every n-th camera frame")
    frame_queue: int = _key(8, lo=1, hi=1024, doc="frames waiting for the writer; the oldest is dropped")
    data_queue: int = _key(8192, lo=16, hi=1_000_000,
                           doc="GNSS/IMU/wheel/estimates waiting for the writer; the oldest is dropped")
    foxglove_views: bool = _key(True, doc="also write CameraInfo and NavSatFix views for Foxglove's panels")
    retry_s: float = _key(2.0, unit="s", lo=0.01, hi=600.0, doc="first retry after a write failure")
    retry_max_s: float = _key(60.0, unit="s", lo=0.01, hi=3600.0, doc="longest wait between retries")

    def __post_init__(self) -> None:
        for key_name, spec in _specs().items():
            value = tomlschema.check_value(spec, getattr(self, key_name), SETTINGS_SOURCE)
            object.__setattr__(self, key_name, value)

    def check(self, source: str = SETTINGS_SOURCE) -> RecordingSettings:
        """The checks across keys (ConfigError naming `source`); returns self."""
        if self.max_total_mb < 2 * self.segment_mb:
            raise ConfigError(source, f"must be at least twice segment_mb ({2 * self.segment_mb:g} MiB; got "
                              f"{self.max_total_mb:g} MiB), so that the quota holds a closed segment and the "
                              f"open one", section="recording", key="max_total_mb")
        if self.retry_max_s < self.retry_s:
            raise ConfigError(source, f"must be at least retry_s ({self.retry_s:g} s; got {self.retry_max_s:g} s)",
                              section="recording", key="retry_max_s")
        if not self.directory.strip():
            raise ConfigError(source, "must name a directory", section="recording", key="directory")
        return self

    @classmethod
    def from_mapping(cls, values: dict[str, Any], source: str = "<dict>") -> RecordingSettings:
        """From a [recording] table: unknown keys, wrong types and ranges are ConfigErrors naming `source`."""
        schema = tomlschema.Schema(_Root, {"recording": cls})
        return schema.from_mapping({"recording": dict(values)}, source).recording.check(source)


@dataclass(frozen=True)
class _Root:
    recording: RecordingSettings = None  # type: ignore[assignment]


_SPECS: dict | None = None


def _specs() -> dict:
    global _SPECS
    if _SPECS is None:
        _SPECS = tomlschema.Schema(_Root, {"recording": RecordingSettings}).specs("recording")
    return _SPECS


# -- encoding --------------------------------------------------------------------------------------
class _Encoder:
    """Samples -> [(role, CDR bytes)]: the lossless message(s), then the Foxglove views."""

    def __init__(self, views: bool) -> None:
        ts = self.ts = typestore()
        self.views = views
        t = ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.Image, self.CameraInfo = t["sensor_msgs/msg/Image"], t["sensor_msgs/msg/CameraInfo"]
        self.Roi = t["sensor_msgs/msg/RegionOfInterest"]
        self.NavSatFix, self.NavSatStatus = t["sensor_msgs/msg/NavSatFix"], t["sensor_msgs/msg/NavSatStatus"]

    def _cdr(self, msg) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))

    def header(self, stamp_ns: int, frame_id: str):
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return self.Header(stamp=self.Time(sec=sec, nanosec=nanosec), frame_id=frame_id)

    def encode(self, kind: str, obj: Any, log_ns: int) -> list[tuple[str, bytes]]:
        if kind == "rgbd":
            return self._frame(obj, log_ns)
        msgtype = ROLES[kind][1]
        out = [(kind, self._cdr(to_msg(msgtype, obj)))]
        if self.views and kind == "gnss":
            # one view topic for every receiver; the frame id tells them apart on Foxglove's Map panel
            frame_id = "gnss_link" if obj.receiver == "gnss" else f"{obj.receiver}_link"
            out.append(("gnss_fix", self._cdr(self._navsat(log_ns, frame_id, obj.fix_quality, obj.lat_deg,
                                                            obj.lon_deg, obj.altitude_m, obj.lon_sd_m,
                                                            obj.lat_sd_m))))
        elif self.views and kind == "status":
            quality = 4 if obj.converged else 1
            out.append(("estimate_fix", self._cdr(self._navsat(log_ns, "base_link", quality, obj.lat_deg,
                                                                obj.lon_deg, None, obj.sd_x_m, obj.sd_y_m))))
        return out

    def _frame(self, f: RgbdFrame, log_ns: int) -> list[tuple[str, bytes]]:
        rgb, depth = np.asarray(f.rgb), np.asarray(f.depth_mm)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise DataError(f"frame {f.frame_number}: colour must be (H, W, 3) uint8 (got {rgb.shape} {rgb.dtype})")
        if depth.dtype != np.uint16 or depth.shape != rgb.shape[:2]:
            raise DataError(f"frame {f.frame_number}: depth must be (H, W) uint16 like the colour image "
                            f"(got {depth.shape} {depth.dtype})")
        h, w = rgb.shape[:2]
        info = to_msg("seetree_msgs/msg/RgbdFrameInfo", f, width=w, height=h)
        header = self.header(log_ns, CAMERA_FRAME_ID)
        rgb_msg = self.Image(header=header, height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3,
                             data=np.ascontiguousarray(rgb).reshape(-1))
        depth_le = np.ascontiguousarray(depth, dtype="<u2")
        depth_msg = self.Image(header=header, height=h, width=w, encoding="16UC1", is_bigendian=0, step=w * 2,
                               data=depth_le.view(np.uint8).reshape(-1))
        out = [("frame", self._cdr(info)), ("rgb", self._cdr(rgb_msg)), ("depth", self._cdr(depth_msg))]
        if self.views:
            k = np.array([f.fx_px, 0.0, f.cx_px, 0.0, f.fy_px, f.cy_px, 0.0, 0.0, 1.0], np.float64)
            p = np.array([f.fx_px, 0.0, f.cx_px, 0.0, 0.0, f.fy_px, f.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0], np.float64)
            out.append(("camera_info", self._cdr(self.CameraInfo(
                header=header, height=h, width=w, distortion_model="plumb_bob", d=np.zeros(5, np.float64), k=k,
                r=np.eye(3, dtype=np.float64).reshape(-1), p=p, binning_x=0, binning_y=0,
                roi=self.Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)))))
        return out

    def _navsat(self, log_ns: int, frame_id: str, quality: int, lat, lon, alt, east_sd, north_sd):
        has_fix = lat is not None and lon is not None and quality > 0
        status = QUALITY_TO_NAVSAT_STATUS.get(int(quality), 0) if has_fix else -1
        cov = np.zeros(9, np.float64)
        cov_type = 0
        if has_fix and east_sd is not None and north_sd is not None:
            cov[0], cov[4], cov[8] = east_sd * east_sd, north_sd * north_sd, 4.0 * max(east_sd, north_sd) ** 2
            cov_type = 2  # COVARIANCE_TYPE_DIAGONAL_KNOWN
        return self.NavSatFix(header=self.header(log_ns, frame_id),
                              status=self.NavSatStatus(status=status, service=1),
                              latitude=float(lat) if has_fix else math.nan,
                              longitude=float(lon) if has_fix else math.nan,
                              altitude=float(alt) if has_fix and alt is not None else math.nan,
                              position_covariance=cov, position_covariance_type=cov_type)


# -- one open segment ------------------------------------------------------------------------------
class _CountingFile:
    """What the mcap Writer writes to: every write goes straight to the kernel (no user-space
    buffer that kill -9 would lose); counts the bytes."""

    def __init__(self, raw, check: Callable[[], None] | None = None) -> None:
        self.raw = raw
        self.position = 0
        self.check = check  # raises the injected disk fault, if any (Recorder.inject_disk_fault)

    def write(self, data) -> int:
        if self.check is not None:
            self.check()
        view = memoryview(data)
        done = 0
        while done < len(view):
            n = self.raw.write(view[done:])
            if n is None or n <= 0:
                raise OSError(errno.EIO, "short write")
            done += n
        self.position += done
        return done

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        if self.check is not None:
            self.check()
        os.fsync(self.raw.fileno())

    def close(self) -> None:
        self.raw.close()


def _open_file(path: Path):
    return open(path, "xb", buffering=0)


class _Segment:
    def __init__(self, part_path: Path, raw, settings: RecordingSettings, metadata: dict[str, str],
                 check: Callable[[], None] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.part_path = part_path
        self.final_path = part_path.with_name(part_path.name[: -len(".part")])
        self.file = _CountingFile(raw, check)
        self.pending_kinds: dict[str, int] = {}  # messages in the chunk not yet written, by kind
        compression = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD,
                       "none": CompressionType.NONE}[settings.compression]
        self.writer = Writer(self.file, chunk_size=int(settings.chunk_kb) * 1024, compression=compression)
        self.writer.start(profile=PROFILE, library=f"seetree-appliance {__version__} recorder")
        self.writer.add_metadata(METADATA_NAME, metadata)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.pending_bytes = 0  # message bytes in the chunk not yet written
        self.messages = 0
        self.writer.flush()

    @property
    def size_bytes(self) -> int:
        return self.file.position + self.pending_bytes

    def channel(self, role: str) -> int:
        cid = self._channels.get(role)
        if cid is None:
            topic, msgtype = ROLES[role]
            sid = self._schemas.get(msgtype)
            if sid is None:
                sid = self._schemas[msgtype] = self.writer.register_schema(msgtype, SCHEMA_ENCODING,
                                                                           schema_data(msgtype))
            cid = self._channels[role] = self.writer.register_channel(topic, MESSAGE_ENCODING, sid,
                                                                      {"seetree_role": role})
        return cid

    def add(self, role: str, log_ns: int, publish_ns: int, sequence: int, data: bytes) -> None:
        cid = self.channel(role)
        before = self.file.position
        self.writer.add_message(cid, log_ns, data, publish_ns, sequence & 0xFFFFFFFF)
        self.messages += 1
        if self.file.position != before:  # a chunk was written
            self.pending_bytes = 0
        else:
            self.pending_bytes += len(data) + 31

    def flush(self) -> None:
        self.writer.flush()
        self.pending_bytes = 0
        self.pending_kinds = {}

    def close(self) -> Path:
        """Summary + footer, fsync, rename to .mcap, fsync the directory."""
        self.writer.finish()
        self.pending_bytes = 0
        self.file.fsync()
        self.file.close()
        os.rename(self.part_path, self.final_path)
        _fsync_dir(self.final_path.parent)
        return self.final_path

    def abandon(self) -> None:
        """After a write error: release the file, leave the .part as it is (readable to its last chunk)."""
        try:
            self.file.close()
        except OSError:
            pass


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _utc_name(wall_ns: int) -> str:
    return datetime.fromtimestamp(wall_ns / 1e9, tz=timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def _free_bytes(directory: Path) -> int:
    st = os.statvfs(directory)
    return st.f_bavail * st.f_frsize


def describe_os_error(exc: OSError, action: str, directory: Path) -> str:
    """One line saying what failed and what to do about it."""
    code = exc.errno
    what = f"{action}: {exc.strerror or exc}"
    if code == errno.ENOSPC:
        return (f"disk full ({what}); recording paused, earlier segments are intact; free space on the "
                f"file system of {directory} or lower recording.max_total_mb")
    if code == errno.EDQUOT:
        return f"disk quota exceeded ({what}); recording paused; raise the user's quota or lower recording.max_total_mb"
    if code == errno.EROFS:
        return (f"read-only file system ({what}); recording stopped; remount {directory} read-write "
                f"or set recording.directory to a writable place")
    if code in (errno.EACCES, errno.EPERM):
        return (f"permission denied ({what}); recording stopped; give the service user write access to "
                f"{directory} or set recording.directory")
    if code == errno.EIO:
        return f"I/O error ({what}); recording paused; the storage may be failing (check dmesg)"
    name = errno.errorcode.get(code or 0, "")
    return f"{what}{f' [{name}]' if name else ''}; recording paused"


# -- recovery of leftovers -------------------------------------------------------------------------
def recover_segment(part_path: str | Path, *, stop: threading.Event | None = None) -> Path | None:
    """Turn a `.mcap.part` left by kill -9 or a power loss into a closed `.mcap` holding every
    complete message (same bytes, times and order), then delete the `.part`. Returns the new
    path, or None when the part held no data (it is deleted) or `stop` was set (it is kept).
    OSError (e.g. disk full) leaves the `.part` as it was."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    part = Path(part_path)
    final = part.with_name(part.name[: -len(".part")])
    tmp = final.with_name(final.name + RECOVERING_SUFFIX)
    report = SegmentReport(part)
    records = scan_records(part, report)
    writer = None
    out = None
    try:
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for rec in records:
            if stop is not None and stop.is_set():
                return None
            if isinstance(rec, Metadata):
                if writer is None:
                    out = _CountingFile(open(tmp, "wb", buffering=0))
                    writer = Writer(out, compression=CompressionType.LZ4)
                    writer.start(profile=PROFILE, library=f"seetree-appliance {__version__} recover")
                    pending_meta = dict(rec.metadata)
                    pending_meta["recovered_from"] = part.name
                    writer.add_metadata(rec.name, pending_meta)
                else:
                    writer.add_metadata(rec.name, dict(rec.metadata))
            elif writer is None:
                continue
            elif isinstance(rec, Schema):
                schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.schema_id in schema_ids:
                channel_ids[rec.id] = writer.register_channel(rec.topic, rec.message_encoding,
                                                              schema_ids[rec.schema_id], dict(rec.metadata))
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                                   rec.sequence)
        if writer is None:
            part.unlink()
            logger.info("recording: %s held no data (cut before its first record); removed", part.name)
            return None
        writer.add_metadata("seetree_recovery", {"cut_bytes": str(report.cut_bytes), "messages": str(report.messages),
                                                 "problem": report.problem})
        writer.finish()
        out.fsync()
        out.close()
        out = None
        os.rename(tmp, final)
        part.unlink()
        _fsync_dir(final.parent)
        logger.info("recording: recovered %s -> %s (%d messages; %d bytes cut: %s)", part.name, final.name,
                    report.messages, report.cut_bytes, report.problem)
        return final
    finally:
        records.close()
        if out is not None:
            try:
                out.close()
            except OSError:
                pass
        if tmp.exists():
            try:
                tmp.unlink()
            except OSError:
                pass


def _publish_ns(obj: Any) -> int:
    """MCAP publish time: the sample's own monotonic time (receipt_s, or a snapshot's monotonic_s) in ns."""
    t = getattr(obj, "receipt_s", None)
    if t is None:
        t = getattr(obj, "monotonic_s", 0.0)
    try:
        t = float(t)
    except (TypeError, ValueError):
        return 0
    return round(t * 1e9) if math.isfinite(t) and 0.0 <= t < 1.8e10 else 0


# -- the recorder ----------------------------------------------------------------------------------
class Recorder:
    """Writes samples and estimates to MCAP segments in `directory` from its own thread.

    Hooks for tests and for the lead's wiring: `clock_ns` (monotonic) and `wall_ns` (UNIX time) make
    the log times; `opener(path)` opens a new segment file for writing (default: exclusive create,
    unbuffered); `free_bytes(directory)` says how much the file system has left.
    """

    def __init__(self, directory: str | Path | None = None, settings: RecordingSettings | None = None, *,
                 clock_ns: Callable[[], int] = time.monotonic_ns, wall_ns: Callable[[], int] = time.time_ns,
                 opener: Callable[[Path], Any] = _open_file,
                 free_bytes: Callable[[Path], int] = _free_bytes, metadata: dict[str, str] | None = None) -> None:
        self.settings = (settings or RecordingSettings()).check()
        # written into every segment's metadata beside the recorder's own keys (the appliance: its
        # config and the map and model it ran with, for `seetree replay`)
        self.extra_metadata = {str(k): str(v) for k, v in (metadata or {}).items()}
        self.directory = Path(directory if directory is not None else self.settings.directory)
        self._clock_ns = clock_ns
        self._wall_ns = wall_ns
        self._opener = opener
        self._free_bytes = free_bytes
        self._mono0 = clock_ns()
        self._wall0 = wall_ns()
        self.session = f"{_utc_name(self._wall0)}-{os.getpid()}"
        self._cond = threading.Condition()
        self._frames: collections.deque = collections.deque()
        self._data: collections.deque = collections.deque()
        self._seq = 0
        self._last_log_ns = 0
        self._frame_count = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()  # set once the first segment was opened (or failed to open)
        self._closed = False
        self._close_result = True
        self._drain_deadline_ns: int | None = None
        self._done_seq = 0
        self._flush_wanted = 0
        self._flushed_seq = 0
        self._unsubscribe: list[Callable[[], None]] = []
        # writer-thread state (read by stats() under the lock)
        self._state = "idle"
        self._segment: _Segment | None = None
        self._segment_started_ns = 0
        self._last_flush_ns = 0
        self._last_sync_ns = 0
        self._retry_at_ns: int | None = None
        self._backoff_s = self.settings.retry_s
        self._next_seq = 1
        self._session_segments = 0
        self._counts = {
            "messages": dict.fromkeys(COUNTED_KINDS, 0),
            "dropped": dict.fromkeys(COUNTED_KINDS, 0),  # queue full
            "dropped_degraded": dict.fromkeys(COUNTED_KINDS, 0),  # not recording (degraded, closing)
        }
        self._segments_written = 0
        self._bytes_written = 0
        self._bytes_on_disk = 0
        self._segments_on_disk = 0
        self._deleted = 0
        self._recovered = 0
        self._rejected = 0
        self._skipped_frames = 0
        self._errors = 0
        self._last_error = ""
        self._message = "not started"
        self._degraded_since_ns: int | None = None
        self._abandoned: list[Path] = []  # .part files left by a write failure, recovered once writing works
        self._drops_logged: dict[str, int] = dict.fromkeys(COUNTED_KINDS, 0)
        self._drops_logged_ns = 0
        self._disk_fault: int | None = None  # inject_disk_fault

    # -- control ----------------------------------------------------------------------------------
    def start(self) -> Recorder:
        if self._thread is not None:
            raise RuntimeError("recorder already started")
        if self._closed:  # closed before it was started: stays closed
            return self
        if not self.settings.enabled:
            self._set_state("disabled", "recording is off (recording.enabled = false)")
            self._closed = True
            return self
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        return self

    def attach(self, sensor_threads: Iterable[Any] = (), hub: Any = None) -> Recorder:
        """Listen to these SensorThreads and StatusHub (unsubscribed from the hub on close)."""
        for t in sensor_threads:
            t.add_listener(self.record)
        if hub is not None:
            self._unsubscribe.append(hub.subscribe(self.record))
        return self

    def record(self, item: Any) -> None:
        """Queue one sample or snapshot; never blocks. Unknown types are ignored (counted as rejected)."""
        kind = KIND_OF.get(type(item))
        if kind is None:
            with self._cond:
                self._rejected += 1
            return
        now = self._clock_ns()
        with self._cond:
            if self._closed or self._stop.is_set():
                return
            if kind == "rgbd":
                self._frame_count += 1
                if (self._frame_count - 1) % self.settings.frame_stride:
                    self._skipped_frames += 1
                    return
            log_ns = max(self._wall0 + (now - self._mono0), self._last_log_ns)
            self._last_log_ns = log_ns
            self._seq += 1
            queue, limit = ((self._frames, self.settings.frame_queue) if kind == "rgbd"
                            else (self._data, self.settings.data_queue))
            if len(queue) >= limit:
                old = queue.popleft()
                self._counts["dropped"][old[1]] += 1
            queue.append((self._seq, kind, item, log_ns))
            self._cond.notify()

    __call__ = record

    def inject_disk_fault(self, code: int | None) -> None:
        """Fault injection (the fault suite): while `code` (an errno: ENOSPC, EROFS, EDQUOT, EIO) is
        set, every open, write and fsync of a segment fails with it, and ENOSPC or EDQUOT also
        leave no free space; None: the disk works again (the next retry records again)."""
        with self._cond:
            self._disk_fault = int(code) if code is not None else None

    def _check_disk_fault(self, path: Path | None = None) -> None:
        code = self._disk_fault
        if code is not None:
            raise OSError(code, os.strerror(code), str(path or self.directory))

    def _free_now(self) -> int:
        if self._disk_fault in (errno.ENOSPC, errno.EDQUOT):
            return 0
        return self._free_bytes(self.directory)

    def wait_ready(self, timeout_s: float = 5.0) -> bool:
        """True once start-up is over: leftovers recovered and the first segment open (or the
        recorder degraded, saying why in stats())."""
        return self._ready.wait(timeout_s)

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything queued before this call is written and its chunk handed to the
        kernel (readable by another process); True when done within `timeout_s`."""
        if not self.wait_ready(timeout_s):
            return False
        with self._cond:
            target = self._seq
            if self._thread is None or not self._thread.is_alive():
                return False
            self._flush_wanted = max(self._flush_wanted, target)
            self._cond.notify_all()
            return self._cond.wait_for(lambda: self._flushed_seq >= target or self._thread is None
                                       or not self._thread.is_alive(), timeout=timeout_s) and \
                self._flushed_seq >= target

    def close(self, timeout_s: float = 1.0) -> bool:
        """Write what is queued (for up to half of `timeout_s`; the rest is counted as dropped), close the
        segment (summary, fsync, rename) and stop the thread. Idempotent; True when all of it happened."""
        for unsubscribe in self._unsubscribe:
            unsubscribe()
        self._unsubscribe.clear()
        with self._cond:
            if self._closed and self._stop.is_set():
                return self._close_result
            self._closed = True
            self._drain_deadline_ns = self._clock_ns() + int(timeout_s * 0.5e9)
            self._stop.set()
            self._cond.notify_all()
        if self._thread is None:
            self._set_state("stopped", "closed before it started")
            return True
        self._thread.join(timeout_s)
        self._close_result = not self._thread.is_alive()
        if not self._close_result:
            logger.warning("recorder did not close within %.1f s (the open segment stays a .part)", timeout_s)
        return self._close_result

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def state(self) -> str:
        with self._cond:
            return self._state

    def stats(self) -> dict[str, Any]:
        """Plain values for the stats line, the status page and tests."""
        now = self._clock_ns()
        with self._cond:
            seg = self._segment
            drops = sum(self._counts["dropped"].values()) + sum(self._counts["dropped_degraded"].values())
            return {
                "state": self._state,
                "message": self._message,
                "directory": str(self.directory),
                "session": self.session,
                "segment": seg.part_path.name if seg is not None else None,
                "segment_bytes": seg.size_bytes if seg is not None else 0,
                "segments_written": self._segments_written,
                "segments_on_disk": self._segments_on_disk,
                "bytes_on_disk": self._bytes_on_disk,
                "bytes_written": self._bytes_written,
                "messages": dict(self._counts["messages"]),
                "dropped": dict(self._counts["dropped"]),
                "dropped_degraded": dict(self._counts["dropped_degraded"]),
                "drops": drops,
                "queued_frames": len(self._frames),
                "queued_data": len(self._data),
                "skipped_frames": self._skipped_frames,
                "rejected": self._rejected,
                "deleted_segments": self._deleted,
                "recovered_segments": self._recovered,
                "errors": self._errors,
                "last_error": self._last_error,
                "degraded_for_s": (None if self._degraded_since_ns is None
                                   else round((now - self._degraded_since_ns) / 1e9, 1)),
                "retry_in_s": (None if self._retry_at_ns is None or self._state != "degraded"
                               else round(max(0, self._retry_at_ns - now) / 1e9, 1)),
            }

    def brief_stats(self) -> dict[str, Any]:
        """The few values for the one-a-second stats line (logs.StatsLine): state, segment, drops, error."""
        st = self.stats()
        return {"state": st["state"], "segment": st["segment"] or "-",
                "mib_on_disk": round(st["bytes_on_disk"] / MIB, 1), "segments": st["segments_on_disk"],
                "drops": st["drops"], "errors": st["errors"],
                "last_error": st["last_error"] if st["state"] == "degraded" else ""}

    # -- the writer thread ------------------------------------------------------------------------
    def _set_state(self, state: str, message: str) -> None:
        with self._cond:
            changed = state != self._state or (state == "degraded" and message != self._message)
            self._state = state
            self._message = message
            if state == "degraded":
                if self._degraded_since_ns is None:
                    self._degraded_since_ns = self._clock_ns()
            else:
                self._degraded_since_ns = None
        if changed:
            (logger.warning if state == "degraded" else logger.info)("recorder %s: %s", state, message)

    def _pop(self, timeout_s: float):
        with self._cond:
            if not self._frames and not self._data and not self._stop.is_set() and \
                    self._flush_wanted <= self._flushed_seq:
                self._cond.wait(timeout_s)
            f = self._frames[0] if self._frames else None
            d = self._data[0] if self._data else None
            if f is None and d is None:
                return None
            return (self._frames if d is None or (f is not None and f[0] < d[0]) else self._data).popleft()

    def _run(self) -> None:
        try:
            try:
                self._prepare_directory()
            finally:
                self._ready.set()
            while True:
                now = self._clock_ns()
                if self._stop.is_set():
                    item = self._pop(0)
                    if item is None:
                        break
                    if self._drain_deadline_ns is not None and now > self._drain_deadline_ns:
                        with self._cond:
                            self._counts["dropped_degraded"][item[1]] += 1
                        self._drop_rest()
                        break
                else:
                    item = self._pop(self._wait_s(now))
                if item is not None:
                    self._handle(item)
                self._tick(self._clock_ns())
        except Exception as exc:  # a bug must not die silently: the state says so
            logger.exception("recorder: unexpected error")
            self._errors += 1
            self._last_error = f"unexpected {type(exc).__name__}: {exc}"
            self._set_state("degraded", f"recorder failed ({self._last_error}); recording stopped")
        finally:
            self._finish()

    def _wait_s(self, now: int) -> float:
        s = self.settings
        due = [self._last_flush_ns + int(s.flush_s * 1e9)]
        if self._segment is not None:
            due.append(self._segment_started_ns + int(s.segment_s * 1e9))
        if self._retry_at_ns is not None and self._state == "degraded":
            due.append(self._retry_at_ns)
        return min(0.5, max(0.001, (min(due) - now) / 1e9))

    def _drop_rest(self) -> None:
        with self._cond:
            rest = list(self._frames) + list(self._data)
            self._frames.clear()
            self._data.clear()
            for item in rest:
                self._counts["dropped_degraded"][item[1]] += 1
                self._done_seq = max(self._done_seq, item[0])
        if rest:
            logger.warning("recorder: %d queued items not written (close timed out)", len(rest))

    def _prepare_directory(self) -> None:
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            for p in self.directory.glob("*" + RECOVERING_SUFFIX):
                p.unlink()
        except OSError as exc:
            self._fail(exc, f"preparing {self.directory}")
            return
        segments = list_segments(self.directory)
        if segments:
            self._next_seq = segments[-1].seq + 1
        for seg in segments:
            if seg.partial and not self._stop.is_set():
                try:
                    if recover_segment(seg.path, stop=self._stop) is not None:
                        self._recovered += 1
                except (OSError, DataError) as exc:
                    logger.warning("recording: could not recover %s (%s); it stays a .part, readable up "
                                   "to its last complete chunk", seg.path.name, exc)
        self._open_segment()

    def _open_segment(self) -> None:
        now = self._clock_ns()
        self._retry_at_ns = None
        s = self.settings
        try:
            free = self._free_now()
        except OSError as exc:
            self._fail(exc, f"checking free space in {self.directory}")
            return
        if free < s.min_free_mb * MIB:
            self._pause(f"disk nearly full: {free / MIB:.0f} MiB free in {self.directory}, below "
                        f"recording.min_free_mb = {s.min_free_mb:g} MiB; recording paused (nothing deleted), "
                        f"earlier segments are intact; free space or lower recording.max_total_mb")
            return
        self._enforce_quota(reserve=int(s.segment_mb * MIB))
        wall = self._wall0 + (now - self._mono0)
        start = _utc_name(wall)
        seq = self._next_seq
        part = self.directory / segment_file_name(seq, start, partial=True)
        meta = {**self.extra_metadata, "format": FORMAT, "session": self.session, "segment_seq": str(seq),
                "session_segment": str(self._session_segments), "start_utc": start,
                "start_unix_ns": str(wall), "mono_anchor_ns": str(self._mono0), "wall_anchor_ns": str(self._wall0),
                "host": socket.gethostname(), "software": f"seetree-appliance {__version__}",
                "compression": s.compression}
        raw = None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)  # e.g. removed or remounted since
            self._check_disk_fault(part)
            raw = self._opener(part)
            self._next_seq = seq + 1
            segment = _Segment(part, raw, s, meta, self._check_disk_fault)
        except ImportError as exc:  # the mcap package (or its compressor) is not installed
            if raw is not None:
                raw.close()
                part.unlink(missing_ok=True)
            self._pause(f"cannot record: {exc}; install the 'mcap' package (and 'zstandard' / 'lz4' for "
                        f"recording.compression = {s.compression!r})")
            return
        except OSError as exc:
            if raw is not None:
                try:
                    raw.close()
                except OSError:
                    pass
                # created but its header failed (a full disk): closed or removed once writing works
                self._abandoned.append(part)
            self._fail(exc, f"opening {part.name}")
            return
        with self._cond:
            self._segment = segment
            self._session_segments += 1
        self._segment_started_ns = self._last_flush_ns = self._last_sync_ns = now
        self._backoff_s = s.retry_s
        self._set_state("recording", f"recording to {part.name}")
        for left in list(self._abandoned):  # writing works again: close what a failure left open
            try:
                if left.exists() and recover_segment(left, stop=self._stop) is not None:
                    with self._cond:
                        self._recovered += 1
                self._abandoned.remove(left)
            except (OSError, DataError) as exc:
                logger.warning("recording: could not recover %s yet (%s)", left.name, exc)
                break

    def _pause(self, message: str) -> None:
        with self._cond:
            self._last_error = message
        self._retry_at_ns = self._clock_ns() + int(self._backoff_s * 1e9)
        self._backoff_s = min(self._backoff_s * 2.0, self.settings.retry_max_s)
        self._set_state("degraded", message)

    def _fail(self, exc: OSError, action: str) -> None:
        seg = self._segment
        if seg is not None:
            seg.abandon()
            self._abandoned.append(seg.part_path)
            with self._cond:
                self._segment = None
                for kind, n in seg.pending_kinds.items():  # in the chunk that never reached the disk
                    self._counts["messages"][kind] -= n
                    self._counts["dropped_degraded"][kind] += n
        message = describe_os_error(exc, action, self.directory)
        with self._cond:
            self._errors += 1
        self._pause(message)

    def _handle(self, item) -> None:
        seq, kind, obj, log_ns = item
        try:
            if self._rotation_due(self._clock_ns()):
                try:
                    self._rotate()
                except OSError as exc:
                    self._fail(exc, f"closing {self._segment.part_path.name if self._segment else 'a segment'}")
            if self._segment is None:
                with self._cond:
                    self._counts["dropped_degraded"][kind] += 1
                return
            try:
                parts = self._encoder.encode(kind, obj, log_ns)
            except (DataError, ValueError, TypeError, OverflowError) as exc:
                with self._cond:
                    self._rejected += 1
                    self._last_error = f"{kind} sample not recorded: {exc}"
                return
            publish_ns = _publish_ns(obj)
            seg = self._segment
            before = seg.file.position
            try:
                for role, data in parts:
                    seg.add(role, log_ns, publish_ns, seq, data)
            except OSError as exc:
                self._fail(exc, f"writing {seg.part_path.name}")
                with self._cond:
                    self._counts["dropped_degraded"][kind] += 1
                return
            with self._cond:
                self._counts["messages"][kind] += 1
                self._bytes_written += seg.file.position - before
            if seg.file.position != before:  # a chunk went out, this message in it
                seg.pending_kinds = {}
            else:
                seg.pending_kinds[kind] = seg.pending_kinds.get(kind, 0) + 1
        finally:
            with self._cond:
                self._done_seq = max(self._done_seq, seq)

    @property
    def _encoder(self) -> _Encoder:
        enc = getattr(self, "_encoder_obj", None)
        if enc is None:
            enc = self._encoder_obj = _Encoder(self.settings.foxglove_views)
        return enc

    def _tick(self, now: int) -> None:
        s = self.settings
        seg = self._segment
        flush_due = self._flush_wanted > self._flushed_seq and self._nothing_queued_upto(self._flush_wanted)
        if seg is not None:
            try:
                if flush_due or now - self._last_flush_ns >= s.flush_s * 1e9:
                    before = seg.file.position
                    seg.flush()
                    with self._cond:
                        self._bytes_written += seg.file.position - before
                    self._last_flush_ns = now
                    self._check_space()
                    self._log_drops(now)
                if self._segment is not None and now - self._last_sync_ns >= s.sync_s * 1e9:
                    seg.file.fsync()
                    self._last_sync_ns = now
                if self._rotation_due(now):
                    self._rotate()
            except OSError as exc:
                self._fail(exc, f"writing {seg.part_path.name}")
        elif self._state == "degraded" and self._retry_at_ns is not None and now >= self._retry_at_ns \
                and not self._stop.is_set():
            self._open_segment()
        else:
            self._last_flush_ns = now
        if flush_due:
            with self._cond:
                self._flushed_seq = max(self._flushed_seq, self._flush_wanted)
                self._cond.notify_all()

    def _log_drops(self, now: int) -> None:
        """A warning (at most every 10 s) naming what the full queues dropped since the last one."""
        if now - self._drops_logged_ns < 10e9:
            return
        with self._cond:
            current = dict(self._counts["dropped"])
        new = {k: current[k] - self._drops_logged[k] for k in current if current[k] > self._drops_logged[k]}
        if new:
            logger.warning("recorder: queue full, dropped %s (the disk is too slow; frames go first)",
                           ", ".join(f"{n} {k}" for k, n in new.items()))
            self._drops_logged = current
            self._drops_logged_ns = now

    def _rotation_due(self, now: int) -> bool:
        seg = self._segment
        return seg is not None and seg.messages > 0 and (
            now - self._segment_started_ns >= self.settings.segment_s * 1e9
            or seg.size_bytes >= self.settings.segment_mb * MIB)

    def _rotate(self) -> None:
        self._close_segment()
        if not self._stop.is_set():
            self._open_segment()

    def _nothing_queued_upto(self, seq: int) -> bool:
        with self._cond:
            heads = [q[0][0] for q in (self._frames, self._data) if q]
            return not heads or min(heads) > seq

    def _check_space(self) -> None:
        self._enforce_quota(reserve=0)
        try:
            free = self._free_now()
        except OSError:
            return
        if free < self.settings.min_free_mb * MIB and self._segment is not None:
            self._close_segment()
            self._pause(f"disk nearly full: {free / MIB:.0f} MiB free in {self.directory}, below "
                        f"recording.min_free_mb = {self.settings.min_free_mb:g} MiB; recording paused (nothing "
                        f"deleted), earlier segments are intact; free space or lower recording.max_total_mb")

    def _close_segment(self) -> None:
        seg = self._segment
        if seg is None:
            return
        before = seg.file.position
        final = seg.close()  # OSError: the caller puts us in degraded; the .part stays readable
        with self._cond:
            self._segment = None
            self._segments_written += 1
            self._bytes_written += seg.file.position - before
        logger.info("recording: closed %s (%d messages, %.1f MiB)", final.name, seg.messages,
                    seg.file.position / MIB)
        self._enforce_quota(reserve=0)

    def _enforce_quota(self, reserve: int) -> None:
        """Delete the oldest closed segments while the directory's segments + `reserve` exceed the quota."""
        quota = int(self.settings.max_total_mb * MIB)
        current = self._segment.part_path if self._segment is not None else None
        try:
            segments = [(s, s.path.stat().st_size) for s in list_segments(self.directory)]
        except OSError:
            return
        total = sum(size for _, size in segments)
        deleted = 0
        for seg, size in segments:
            if total + reserve <= quota:
                break
            if seg.path == current:
                continue
            try:
                seg.path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                logger.warning("recording quota: cannot delete %s (%s)", seg.path.name, exc.strerror or exc)
                continue
            total -= size
            deleted += 1
            with self._cond:
                self._deleted += 1
            logger.info("recording quota (%.0f MiB): deleted the oldest segment %s (%.1f MiB)",
                        self.settings.max_total_mb, seg.path.name, size / MIB)
        with self._cond:
            self._bytes_on_disk = total
            self._segments_on_disk = len(segments) - deleted

    def _finish(self) -> None:
        with self._cond:
            rest = list(self._frames) + list(self._data)
            self._frames.clear()
            self._data.clear()
            for item in rest:
                self._counts["dropped_degraded"][item[1]] += 1
        try:
            if self._segment is not None:
                self._close_segment()
        except OSError as exc:
            self._fail(exc, f"closing {self._segment.part_path.name if self._segment else 'the segment'}")
        with self._cond:
            self._flushed_seq = max(self._flushed_seq, self._flush_wanted)
            self._cond.notify_all()
        if self._state == "degraded":
            self._set_state("stopped", f"stopped while degraded: {self._last_error}")
        else:
            self._set_state("stopped", f"closed; {self._segments_written} segment(s) written")


__all__ = ["Recorder", "RecordingSettings", "describe_os_error", "recover_segment"]
