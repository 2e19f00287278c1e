"""Read recordings back: the sensors' samples and the published estimates, bit-exact, in log-time order.

    from seetree_appliance.runtime.recording_reader import read_recording
    reader = read_recording("/var/lib/seetree/recordings")      # a directory of segments, or one file
    for value in reader:                                         # RgbdFrame, GnssFix, Orientation,
        ...                                                      # WheelOdometry, ApplianceStatus
    for rec in read_recording(path).records():                   # the same with log time, kind,
        rec.log_time_ns, rec.kind, rec.value, rec.session        # segment and session
    reader.report()                                              # per segment: complete or cut, why

This module also owns the recording *format* (docs/recording.md): the segment file names, the
`seetree_msgs` message definitions (ROS 2 .msg text, CDR-encoded in MCAP, `ros2msg` schemas),
the topics and which field of which sample goes where. `recorder.py` writes what is defined here.

Order: the recorder stamps every message with its own log time when the sample is handed to it
(non-decreasing, under one lock) and one writer thread writes them in that order, segment after
segment. So file order is log-time order, and the reader streams: segments in sequence-number
order, messages in file order, constant memory (one chunk and at most one frame).

Crash tolerance: a segment is scanned record by record; a record that runs past the end of the
file (kill -9, power loss), a damaged chunk (CRC) or bytes that are no MCAP record end that
segment: everything before is yielded and `report()` says what was cut. A frame whose colour or
depth image was cut is not yielded and is counted (`incomplete_frames`).
"""

from __future__ import annotations

import io
import math
import re
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields
from functools import cache, lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.runtime.events import FilterEvent, TrunkObservations
from seetree_appliance.runtime.status import ApplianceStatus, SensorHealth
from seetree_appliance.sensors.samples import (
    GnssFix,
    Orientation,
    RgbdFrame,
    WheelOdometry,
    frozen_array,
)

# -- the format ------------------------------------------------------------------------------------
FORMAT = "seetree-recording/3"  # 2: frame_number in status; trunks and filter events; 3: GnssFix.receiver
# formats this version reads: format 2 differs only in GnssFix (no `receiver`; read back as "gnss")
READABLE_FORMATS = (FORMAT, "seetree-recording/2")
METADATA_NAME = "seetree_recording"  # the Metadata record every segment starts with
PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
MCAP_MAGIC = b"\x89MCAP0\r\n"

SEGMENT_PREFIX = "seetree"
SEGMENT_RE = re.compile(r"^seetree-(?P<seq>\d{6,})-(?P<start>\d{8}T\d{6}Z)\.mcap(?P<part>\.part)?$")

# the stream names of sensors/rosbag_replay.py, the estimates, and the filter loop's other inputs
KINDS = ("rgbd", "gnss", "imu", "odometry", "status", "trunks", "filter")
KIND_TYPES = {"rgbd": RgbdFrame, "gnss": GnssFix, "imu": Orientation, "odometry": WheelOdometry,
              "status": ApplianceStatus, "trunks": TrunkObservations, "filter": FilterEvent}

# role (channel metadata "seetree_role") -> (default topic, message type). The lossless roles carry
# every field of a sample; the view roles exist for Foxglove's Image, Map and 3D panels.
ROLES: dict[str, tuple[str, str]] = {
    "frame": ("/seetree/camera/frame", "seetree_msgs/msg/RgbdFrameInfo"),
    "rgb": ("/camera/color/image_raw", "sensor_msgs/msg/Image"),
    "depth": ("/camera/depth/image_raw", "sensor_msgs/msg/Image"),
    "gnss": ("/seetree/gnss", "seetree_msgs/msg/GnssFix"),
    "imu": ("/seetree/imu", "seetree_msgs/msg/Orientation"),
    "odometry": ("/seetree/wheel", "seetree_msgs/msg/WheelOdometry"),
    "status": ("/seetree/status", "seetree_msgs/msg/ApplianceStatus"),
    "trunks": ("/seetree/trunks", "seetree_msgs/msg/TrunkObservations"),
    "filter": ("/seetree/filter_events", "seetree_msgs/msg/FilterEvent"),
    # views (written when RecordingSettings.foxglove_views; the reader ignores them)
    "camera_info": ("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo"),
    "gnss_fix": ("/gnss/fix", "sensor_msgs/msg/NavSatFix"),
    "estimate_fix": ("/seetree/estimate/fix", "sensor_msgs/msg/NavSatFix"),
}
VIEW_ROLES = ("camera_info", "gnss_fix", "estimate_fix")

# Field specs: (field name, code). Codes: f float64, i int64, s string, b bool, a trailing "?" =
# may be None (its bit in `none_mask` is set and the value is NaN / 0 / ""); q = tuple of 4 floats
# (float64[4]); p = tuple of (x, y, h) tuples (float64[] flattened); h = tuple of SensorHealth;
# v = float64 array (n,); x = float64 array (n, 2) (flattened); B = bool array (n,) (read-only arrays).
# Bit k of none_mask belongs to the k-th field of the list. Changing a list changes the format.
SPECS: dict[str, tuple[tuple[str, str], ...]] = {
    "seetree_msgs/msg/RgbdFrameInfo": (
        ("receipt_s", "f"), ("device_time_s", "f?"), ("frame_number", "i"), ("depth_scale_m_per_unit", "f"),
        ("fx_px", "f"), ("fy_px", "f"), ("cx_px", "f"), ("cy_px", "f")),
    "seetree_msgs/msg/GnssFix": (
        ("receipt_s", "f"), ("device_time_s", "f?"), ("lat_deg", "f?"), ("lon_deg", "f?"), ("altitude_m", "f?"),
        ("fix_quality", "i"), ("satellites", "i"), ("hdop", "f?"), ("speed_mps", "f?"), ("course_deg", "f?"),
        ("lat_sd_m", "f?"), ("lon_sd_m", "f?"), ("date_utc", "s?"), ("receiver", "s")),
    "seetree_msgs/msg/Orientation": (
        ("receipt_s", "f"), ("device_time_s", "f?"), ("quaternion_ijkr", "q"), ("yaw_rad", "f"),
        ("heading_map_rad", "f"), ("accuracy_rad", "f?"), ("status", "i")),
    "seetree_msgs/msg/WheelOdometry": (
        ("receipt_s", "f"), ("device_time_s", "f?"), ("speed_mps", "f"), ("yaw_rate_rps", "f")),
    "seetree_msgs/msg/SensorHealth": (
        ("name", "s"), ("state", "s"), ("rate_hz", "f"), ("last_sample_age_s", "f?"), ("errors", "i"),
        ("drops", "i"), ("fresh", "b")),
    "seetree_msgs/msg/ApplianceStatus": (
        ("seq", "i"), ("monotonic_s", "f"), ("utc_s", "f?"), ("state", "s"), ("converged", "b"), ("x_m", "f?"),
        ("y_m", "f?"), ("heading_rad", "f?"), ("sd_x_m", "f?"), ("sd_y_m", "f?"), ("sd_heading_rad", "f?"),
        ("lat_deg", "f?"), ("lon_deg", "f?"), ("heading_true_deg", "f?"), ("speed_mps", "f?"), ("row", "i?"),
        ("tree_id", "i?"), ("along_row_m", "f?"), ("odometry_source", "s"), ("n_particles", "i"),
        ("sensors", "h"), ("message", "s"), ("particles_xyh", "p"), ("frame_number", "i?")),
    "seetree_msgs/msg/TrunkObservations": (
        ("receipt_s", "f"), ("frame_number", "i"), ("xy_m", "x"), ("width_m", "v"), ("is_post", "B"),
        ("vo_forward_m", "f"), ("perception_ms", "f")),
    "seetree_msgs/msg/FilterEvent": (
        ("receipt_s", "f"), ("frame_number", "i"), ("kind", "s"), ("phase", "s"), ("reason", "s"), ("source", "s"),
        ("seed", "i"), ("n_particles", "i"), ("is_global", "b"), ("centre_x_m", "f"), ("centre_y_m", "f"),
        ("width_m", "f"), ("height_m", "f"), ("rotation_rad", "f"), ("heading_centre_rad", "f"),
        ("heading_range_rad", "f"), ("both_directions", "b")),
}
SPEC_CLASSES = {"seetree_msgs/msg/RgbdFrameInfo": RgbdFrame, "seetree_msgs/msg/GnssFix": GnssFix,
                "seetree_msgs/msg/Orientation": Orientation, "seetree_msgs/msg/WheelOdometry": WheelOdometry,
                "seetree_msgs/msg/SensorHealth": SensorHealth, "seetree_msgs/msg/ApplianceStatus": ApplianceStatus,
                "seetree_msgs/msg/TrunkObservations": TrunkObservations, "seetree_msgs/msg/FilterEvent": FilterEvent}
# Older definitions this version still reads: decode type -> (the type it stands for, its fields).
# A missing field takes the dataclass default. Format 2's GnssFix had no `receiver`.
LEGACY_SPECS: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "seetree_msgs/msg/GnssFixFormat2": ("seetree_msgs/msg/GnssFix", SPECS["seetree_msgs/msg/GnssFix"][:-1]),
}
_ROS_TYPE = {"f": "float64", "i": "int64", "s": "string", "b": "bool", "q": "float64[4]", "p": "float64[]",
             "h": "seetree_msgs/SensorHealth[]", "v": "float64[]", "x": "float64[]", "B": "bool[]"}
_EMPTY = {"f": math.nan, "i": 0, "s": ""}
# the extra fields of RgbdFrameInfo: image sizes, so a frame can be checked against its images
FRAME_INFO_EXTRA = ("uint32 width", "uint32 height")


def _spec(typename: str) -> tuple[tuple[str, str], ...]:
    return SPECS[typename] if typename in SPECS else LEGACY_SPECS[typename][1]


def msg_text(typename: str) -> str:
    """The .msg definition of one seetree_msgs type (a current or a legacy one)."""
    lines = ["uint64 none_mask"] + [f"{_ROS_TYPE[code.rstrip('?')]} {name}" for name, code in _spec(typename)]
    if typename == "seetree_msgs/msg/RgbdFrameInfo":
        lines += list(FRAME_INFO_EXTRA)
    return "\n".join(lines) + "\n"


@lru_cache(maxsize=1)
def typestore():
    """ROS 2 Humble's types plus seetree_msgs (built once)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for typename in (*SPECS, *LEGACY_SPECS):  # SensorHealth before ApplianceStatus: dict order
        types.update(get_types_from_msg(msg_text(typename), typename))
    ts.register(types)
    return ts


@cache
def schema_data(msgtype: str) -> bytes:
    """The ros2msg schema (the type's definition and its dependencies') as MCAP stores it."""
    return typestore().generate_msgdef(msgtype, ros_version=2)[0].encode()


# -- encode / decode of the lossless messages --------------------------------------------------------
def to_msg(typename: str, obj: Any, **extra):
    """A dataclass sample (or snapshot) as the typestore message `typename`."""
    ts = typestore()
    cls = ts.types[typename]
    values: dict[str, Any] = {}
    mask = 0
    for bit, (name, code) in enumerate(SPECS[typename]):
        v = getattr(obj, name)
        base = code.rstrip("?")
        if v is None:
            if not code.endswith("?"):
                raise DataError(f"{type(obj).__name__}.{name} is None; the recording format needs a value")
            mask |= 1 << bit
            v = _EMPTY[base]
        elif base == "f":
            v = float(v)
        elif base == "i":
            v = int(v)
        elif base == "b":
            v = bool(v)
        elif base == "s":
            v = str(v)
        elif base == "q":
            v = np.array([float(x) for x in v], dtype=np.float64)
            if v.shape != (4,):
                raise DataError(f"{type(obj).__name__}.{name} must have 4 values (got {v.shape[0]})")
        elif base == "p":
            v = np.array([float(c) for p in v for c in p], dtype=np.float64)
            if v.size % 3:
                raise DataError(f"{type(obj).__name__}.{name} must be (x, y, heading) triples")
        elif base == "h":
            v = [to_msg("seetree_msgs/msg/SensorHealth", s) for s in v]
        elif base in ("v", "x"):
            arr = np.asarray(v, dtype=np.float64)
            if base == "x" and (arr.ndim != 2 or arr.shape[1] != 2) and arr.size:
                raise DataError(f"{type(obj).__name__}.{name} must be (n, 2) (got {arr.shape})")
            v = np.ascontiguousarray(arr).reshape(-1)
        elif base == "B":
            v = np.ascontiguousarray(np.asarray(v, dtype=bool)).reshape(-1)
        values[name] = v
    return cls(none_mask=mask, **values, **extra)


def from_msg(typename: str, msg: Any, **extra) -> Any:
    """The dataclass back from a decoded message (floats, ints and strings exactly as recorded).
    A legacy type (LEGACY_SPECS) gives the current dataclass, its missing fields at their defaults."""
    mask = int(msg.none_mask)
    values: dict[str, Any] = {}
    for bit, (name, code) in enumerate(_spec(typename)):
        base = code.rstrip("?")
        v = getattr(msg, name)
        if code.endswith("?") and mask >> bit & 1:
            values[name] = None
        elif base == "f":
            values[name] = float(v)
        elif base == "i":
            values[name] = int(v)
        elif base == "b":
            values[name] = bool(v)
        elif base == "s":
            values[name] = str(v)
        elif base == "q":
            values[name] = tuple(float(x) for x in v)
        elif base == "p":
            flat = [float(x) for x in v]
            values[name] = tuple(tuple(flat[k:k + 3]) for k in range(0, len(flat), 3))
        elif base == "h":
            values[name] = tuple(from_msg("seetree_msgs/msg/SensorHealth", s) for s in v)
        elif base in ("v", "x", "B"):
            arr = np.array(v, dtype=bool if base == "B" else np.float64)
            values[name] = frozen_array(arr.reshape(-1, 2) if base == "x" else arr)
    return SPEC_CLASSES[LEGACY_SPECS[typename][0] if typename in LEGACY_SPECS else typename](**values, **extra)


# -- segment names -----------------------------------------------------------------------------------
@dataclass(frozen=True, order=True)
class SegmentName:
    seq: int
    start_utc: str  # YYYYmmddTHHMMSSZ
    partial: bool  # still *.mcap.part: open when the recorder stopped (kill -9, power loss, disk full)
    path: Path = field(compare=False)


def parse_segment_name(path: str | Path) -> SegmentName | None:
    p = Path(path)
    m = SEGMENT_RE.match(p.name)
    if m is None:
        return None
    return SegmentName(int(m["seq"]), m["start"], m["part"] is not None, p)


def segment_file_name(seq: int, start_utc: str, partial: bool = False) -> str:
    return f"{SEGMENT_PREFIX}-{seq:06d}-{start_utc}.mcap" + (".part" if partial else "")


def list_segments(directory: str | Path) -> list[SegmentName]:
    """The segment files of a recording directory, oldest (lowest sequence number) first.
    A *.mcap and a *.mcap.part of the same number (a recovery in progress): the .mcap only."""
    found: dict[int, SegmentName] = {}
    for p in Path(directory).iterdir():
        s = parse_segment_name(p)
        if s is None or not p.is_file():
            continue
        if s.seq not in found or (found[s.seq].partial and not s.partial):
            found[s.seq] = s
    return [found[k] for k in sorted(found)]


# -- scanning one segment ----------------------------------------------------------------------------
@dataclass
class SegmentReport:
    """What reading one segment found."""

    path: Path
    size_bytes: int = 0
    complete: bool = False  # closed properly (footer read)
    read_bytes: int = 0  # bytes up to the end of the last complete record
    messages: int = 0  # MCAP messages read
    samples: int = 0  # samples and estimates yielded
    incomplete_frames: int = 0  # frames whose images were cut
    session: str = ""
    problem: str = ""  # why reading stopped early ("" when complete)

    @property
    def cut_bytes(self) -> int:
        return self.size_bytes - self.read_bytes

    def as_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["path"] = str(self.path)
        d["cut_bytes"] = self.cut_bytes
        return d


_KNOWN_OPCODES = set(range(0x01, 0x10))


def scan_records(path: Path, report: SegmentReport) -> Iterator[Any]:
    """The Header, Metadata, Schema, Channel and Message records of the data section, in file order.

    Stops, with `report.problem` set, at the first record that is incomplete or damaged; sets
    `report.complete` when the footer is reached. Raises DataError only for a file that is no
    MCAP at all (wrong magic) or cannot be opened."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import (
        Channel,
        Chunk,
        DataEnd,
        Footer,
        Header,
        Message,
        Metadata,
        Schema,
    )
    from mcap.stream_reader import breakup_chunk

    try:
        f = open(path, "rb")
    except OSError as exc:
        raise DataError(f"recording {path}: cannot open it ({exc.strerror or exc}).") from None
    with f:
        size = report.size_bytes = _fstat_size(f)
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if len(magic) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(magic):
                report.problem = "cut before the MCAP header (empty segment)"
                return
            raise DataError(f"recording {path}: not an MCAP file (it does not start with the MCAP magic bytes).")
        pos = report.read_bytes = len(MCAP_MAGIC)
        in_summary = False
        readers = {Opcode.HEADER: Header.read, Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read,
                   Opcode.METADATA: Metadata.read}
        while True:
            if pos + 9 > size:
                report.problem = ("ends after the last complete record (not closed)" if pos == size
                                  else f"cut inside a record header at byte {pos}")
                return
            opcode, length = struct.unpack("<BQ", f.read(9))
            if opcode not in _KNOWN_OPCODES and opcode < 0x80:
                report.problem = f"no MCAP record at byte {pos} (opcode 0x{opcode:02x}): damaged or unwritten data"
                return
            end = pos + 9 + length
            if end > size:
                report.problem = (f"last record cut: {Opcode(opcode).name if opcode in _KNOWN_OPCODES else opcode} "
                                  f"at byte {pos} needs {length} bytes, {size - pos - 9} there")
                return
            body = f.read(length)
            stream = ReadDataStream(io.BytesIO(body))
            try:
                if opcode == Opcode.FOOTER:
                    Footer.read(stream)
                    report.read_bytes = end
                    tail = f.read(len(MCAP_MAGIC))
                    if tail == MCAP_MAGIC:
                        report.read_bytes = end + len(MCAP_MAGIC)
                        report.complete = True
                        report.problem = ""
                    else:
                        report.problem = "footer without the closing magic bytes"
                    return
                if opcode == Opcode.DATA_END:
                    DataEnd.read(stream)
                    in_summary = True
                elif in_summary:
                    pass  # the summary repeats schemas and channels and holds the indexes: not needed
                elif opcode == Opcode.CHUNK:
                    records = breakup_chunk(Chunk.read(stream), validate_crc=True)
                    report.read_bytes = end
                    for rec in records:
                        if isinstance(rec, Message):
                            report.messages += 1
                        yield rec
                    pos = end
                    continue
                elif opcode == Opcode.MESSAGE:
                    rec = Message.read(stream, length)
                    report.messages += 1
                    report.read_bytes = end
                    yield rec
                    pos = end
                    continue
                elif opcode in readers:
                    rec = readers[opcode](stream)
                    report.read_bytes = end
                    yield rec
                    pos = end
                    continue
            except DataError:
                raise
            except Exception as exc:  # noqa: BLE001 -- CRC mismatch, bad compression, short fields
                report.problem = f"damaged record at byte {pos} ({type(exc).__name__}: {exc})"
                return
            report.read_bytes = end
            pos = end


def _fstat_size(f) -> int:
    import os

    return os.fstat(f.fileno()).st_size


# -- the reader --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecordedMessage:
    log_time_ns: int  # the recorder's clock when the sample was handed to it (UNIX ns)
    kind: str  # one of KINDS
    value: Any  # RgbdFrame, GnssFix, Orientation, WheelOdometry or ApplianceStatus
    session: str  # the recorder run that wrote it (a restart starts a new session)
    segment: Path


def _image_array(msg: Any, kind: str, where: str) -> np.ndarray:
    h, w = int(msg.height), int(msg.width)
    data = np.asarray(msg.data, dtype=np.uint8)
    if kind == "rgb":
        if msg.encoding != "rgb8" or int(msg.step) != w * 3 or data.size != h * w * 3:
            raise DataError(f"{where}: colour image is {msg.encoding} {w}x{h} step {msg.step} with "
                            f"{data.size} bytes; recordings hold rgb8")
        return frozen_array(data.reshape(h, w, 3).copy())
    if msg.encoding != "16UC1" or int(msg.step) != w * 2 or data.size != h * w * 2:
        raise DataError(f"{where}: depth image is {msg.encoding} {w}x{h} step {msg.step} with "
                        f"{data.size} bytes; recordings hold 16UC1")
    dt = np.dtype(">u2" if msg.is_bigendian else "<u2")
    return frozen_array(data.view(dt).reshape(h, w).astype(np.uint16))


class RecordingReader:
    """Iterates over a recording: a directory of segments, or one segment file.

    `session`: only the segments of that recorder session (see `sessions()`); None: all, in order.
    `kinds`: only these of KINDS (None: all). Iterating yields the values; `records()` the values
    with their log time and origin. `report()` says, per segment, what was read and what was cut.
    """

    def __init__(self, path: str | Path, *, session: str | None = None, kinds: Iterable[str] | None = None) -> None:
        self.path = Path(path)
        self.session = session
        self.kinds = tuple(KINDS if kinds is None else kinds)
        bad = [k for k in self.kinds if k not in KINDS]
        if bad:
            raise DataError(f"recording {self.path}: unknown kind(s) {', '.join(bad)}; choose from {', '.join(KINDS)}")
        if self.path.is_dir():
            self.segments = [s.path for s in list_segments(self.path)]
            if not self.segments:
                raise DataError(f"recording {self.path}: no recording segments in this directory "
                                f"(files named {SEGMENT_PREFIX}-NNNNNN-YYYYmmddTHHMMSSZ.mcap).")
        elif self.path.is_file():
            self.segments = [self.path]
        else:
            raise DataError(f"recording {self.path}: no such file or directory.")
        self._reports: list[SegmentReport] = []

    def __iter__(self) -> Iterator[Any]:
        for rec in self.records():
            yield rec.value

    def records(self) -> Iterator[RecordedMessage]:
        self._reports = []
        for seg in self.segments:
            report = SegmentReport(seg)
            self._reports.append(report)
            reader = self._read_segment(seg, report)
            try:
                yield from reader
            finally:
                reader.close()

    def report(self) -> dict[str, Any]:
        """After (or during) iteration: {"segments": [...], "complete": bool, "cut_bytes", ...}."""
        segs = [r.as_dict() for r in self._reports]
        return {"path": str(self.path), "segments": segs, "complete": all(r.complete for r in self._reports),
                "cut_bytes": sum(r.cut_bytes for r in self._reports),
                "incomplete_frames": sum(r.incomplete_frames for r in self._reports),
                "samples": sum(r.samples for r in self._reports),
                "problems": [f"{r.path.name}: {r.problem}" for r in self._reports if r.problem]}

    def sessions(self) -> list[str]:
        """The sessions of the recording, oldest first (reads each segment's metadata only)."""
        out: list[str] = []
        for seg in self.segments:
            meta = read_segment_metadata(seg)
            if meta is not None and meta.get("session") and meta["session"] not in out:
                out.append(meta["session"])
        return out

    def _read_segment(self, seg: Path, report: SegmentReport) -> Iterator[RecordedMessage]:
        records = scan_records(seg, report)
        try:
            yield from self._segment_messages(records, seg, report)
        finally:
            records.close()

    def _segment_messages(self, records: Iterator[Any], seg: Path,
                          report: SegmentReport) -> Iterator[RecordedMessage]:
        from mcap.records import Channel, Header, Message, Metadata, Schema

        where = f"recording {seg}"
        ts = typestore()
        schemas: dict[int, Any] = {}
        roles: dict[int, tuple[str, str]] = {}  # channel id -> (role, msgtype)
        meta: dict[str, str] | None = None
        pending: dict[str, Any] | None = None  # frame parts of one sequence number
        first = True
        for rec in records:
            if first:
                first = False
                if not isinstance(rec, Header):
                    raise DataError(f"{where}: not a valid MCAP file (no header record).")
                continue
            if meta is None:
                if isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                    meta = dict(rec.metadata)
                    if meta.get("format") not in READABLE_FORMATS:
                        raise DataError(f"{where}: recording format {meta.get('format')!r}; this version reads "
                                        f"{' and '.join(repr(f) for f in READABLE_FORMATS)}.")
                    report.session = meta.get("session", "")
                    if self.session is not None and report.session != self.session:
                        report.problem = f"skipped: session {report.session}, not {self.session}"
                        return
                    continue
                raise DataError(f"{where}: an MCAP file but not a seetree recording "
                                f"(no {METADATA_NAME!r} metadata at its start).")
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                schema = schemas.get(rec.schema_id)
                role = rec.metadata.get("seetree_role", "")
                if schema is None or role not in ROLES:
                    continue  # someone else's channel: ignore it
                msgtype = decode_as = ROLES[role][1]
                if msgtype.startswith("seetree_msgs/") and schema.name == msgtype:
                    # this version's definition, or an older one it still reads (LEGACY_SPECS)
                    found = _fields_of(schema.data)
                    decode_as = next((t for t in (msgtype, *(k for k, (cur, _) in LEGACY_SPECS.items()
                                                             if cur == msgtype))
                                      if found == _fields_of(schema_data(t))), "")
                if schema.name != msgtype or not decode_as:
                    raise DataError(f"{where}, topic {rec.topic}: schema {schema.name} differs from this "
                                    f"version's {msgtype}; the recording was written by another format version.")
                roles[rec.id] = (role, decode_as)
            elif isinstance(rec, Message):
                role, msgtype = roles.get(rec.channel_id, ("", ""))
                if not role or role in VIEW_ROLES:
                    continue
                kind = "rgbd" if role in ("frame", "rgb", "depth") else role
                if kind not in self.kinds:
                    continue
                try:
                    msg = ts.deserialize_cdr(rec.data, msgtype)
                except Exception as exc:  # noqa: BLE001 -- a message that does not decode is damage
                    raise DataError(f"{where}: message {report.messages} ({role}) does not decode "
                                    f"({type(exc).__name__}: {exc}).") from None
                if kind != "rgbd":
                    value = from_msg(msgtype, msg)
                else:
                    if role == "frame":
                        if pending is not None:
                            report.incomplete_frames += 1
                        pending = {"seq": rec.sequence, "frame": msg, "log": rec.log_time}
                        continue
                    if pending is None or pending["seq"] != rec.sequence or role in pending:
                        report.incomplete_frames += 1
                        continue
                    pending[role] = _image_array(msg, role, f"{where}, frame {pending['frame'].frame_number}")
                    if "rgb" not in pending or "depth" not in pending:
                        continue
                    info = pending["frame"]
                    rgb, depth = pending["rgb"], pending["depth"]
                    if rgb.shape[:2] != (info.height, info.width) or depth.shape != rgb.shape[:2]:
                        raise DataError(f"{where}, frame {info.frame_number}: image sizes {rgb.shape} / "
                                        f"{depth.shape} differ from the frame's {info.width}x{info.height}")
                    value = from_msg("seetree_msgs/msg/RgbdFrameInfo", info, rgb=rgb, depth_mm=depth)
                    pending = None
                report.samples += 1
                yield RecordedMessage(int(rec.log_time), kind, value, report.session, seg)
        if first and not report.problem:
            report.problem = "empty"
        if pending is not None:
            report.incomplete_frames += 1
        if meta is None and not report.problem:
            raise DataError(f"{where}: an MCAP file but not a seetree recording (no {METADATA_NAME!r} metadata).")


def _fields_of(schema: bytes) -> list[str]:
    """A ros2msg schema's definition lines, comments and blank lines dropped, spaces normalised."""
    out = []
    for line in schema.decode("utf-8", "replace").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(" ".join(line.split()))
    return out


def read_segment_metadata(path: str | Path) -> dict[str, str] | None:
    """The `seetree_recording` metadata of one segment (None when it was cut before it)."""
    from mcap.records import Metadata

    report = SegmentReport(Path(path))
    records = scan_records(Path(path), report)
    try:
        for rec in records:
            if isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                return dict(rec.metadata)
            if type(rec).__name__ != "Header":
                return None
        return None
    finally:
        records.close()


def read_recording(path: str | Path, *, session: str | None = None,
                   kinds: Iterable[str] | None = None) -> RecordingReader:
    """A reader over a recording directory or one segment file; DataError when it is none."""
    return RecordingReader(path, session=session, kinds=kinds)
