"""Replay ROS 2 bags recorded the way the original system recorded them, as the drivers' samples.

    from seetree_appliance.sensors.rosbag_replay import BagTopics, read_bag
    for sample in read_bag("runs/row12_bag"):            # RgbdFrame, GnssFix, Orientation, WheelOdometry
        ...                                                # in the bag's receive-time order
    read_bag(path, BagTopics(gnss="/fix"), streams=("gnss",))   # other topic names, one stream

Pure Python (the `rosbags` library, typestore ROS2_HUMBLE): no ROS install. A bag is a
directory with a `metadata.yaml` and a `.db3` (sqlite3) file, as `ros2 bag record` writes it.

Conversions (docs/rosbag-replay.md has the full table):

- `sensor_msgs/Image` colour + depth -> `RgbdFrame`, paired only on exact header-stamp
  equality (as the original). Colour `rgb8` or `bgr8` (the original's) -> RGB uint8; depth
  `16UC1`/`mono16` (mm) is copied, `32FC1` (m) becomes uint16 mm (round to nearest; NaN,
  inf, <= 0 and > 65.535 m become 0 = no data). `depth_scale_m_per_unit` is 0.001.
  Intrinsics come from the `sensor_msgs/CameraInfo` topic (same stamp, else the latest
  received, else the first in the bag); without one, from `intrinsics=` or the D435 preset
  for the frame size. `BagReader.stats()["intrinsics_sources"]` says which was used.
  `frame_number` counts the pairs from 0 (an Image carries no frame counter).
- `sensor_msgs/NavSatFix` -> `GnssFix`: status -1/0/1/2 -> fix quality 0/1/2/4;
  `position_covariance` (ENU) -> `lon_sd_m` = sqrt(cov[0]), `lat_sd_m` = sqrt(cov[4]).
  NavSatFix has no satellite count, HDOP, speed, course or date: 0 / None.
- `sensor_msgs/Imu` -> `Orientation`: quaternion (x, y, z, w) = (i, j, k, real); yaw from
  the quaternion; `heading_map_rad` = yaw + `imu_yaw_offset_rad`; `accuracy_rad` =
  sqrt(orientation_covariance[8]) (None when 0); `status` = `imu_status` (Imu has none).
- `nav_msgs/Odometry` -> `WheelOdometry`: twist.twist.linear.x, twist.twist.angular.z.

Every sample's `receipt_s` is the bag's receive time (the rosbag2 log time, ns / 1e9;
for a frame, the later of its two images) and `device_time_s` the header stamp
(sec + nanosec / 1e9, computed as an exact integer of ns then one correctly rounded
division). Problems raise `DataError` naming the bag, the topic and the message index.

`BagReplaySource` follows the `SensorSource` contract for one stream, at real time (or
`speed` times it) or as fast as the consumer reads.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from seetree_appliance.errors import DataError, DeviceError
from seetree_appliance.sensors.samples import (
    GnssFix,
    Orientation,
    RgbdFrame,
    WheelOdometry,
    frozen_array,
)

if TYPE_CHECKING:  # the perception package pulls in onnxruntime and OpenCV: import it only when needed
    from seetree_appliance.perception.width.geometry import Intrinsics

STREAMS = ("rgbd", "gnss", "imu", "odometry")
SAMPLE_TYPES = {"rgbd": RgbdFrame, "gnss": GnssFix, "imu": Orientation, "odometry": WheelOdometry}

MSG_IMAGE = "sensor_msgs/msg/Image"
MSG_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
MSG_NAVSATFIX = "sensor_msgs/msg/NavSatFix"
MSG_IMU = "sensor_msgs/msg/Imu"
MSG_ODOMETRY = "nav_msgs/msg/Odometry"

NS_PER_S = 1_000_000_000
DEPTH_SCALE_M_PER_UNIT = 0.001  # every replayed depth image is in millimetres
RGB_ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")

# sensor_msgs/NavSatStatus.status -> GGA fix quality, and back (the writer's direction).
# GBAS (ground-based augmentation) is what u-blox/Septentrio ROS drivers report for RTK;
# RTK float (5) and dead reckoning (6) have no NavSatStatus of their own.
NAVSAT_STATUS_TO_QUALITY = {-1: 0, 0: 1, 1: 2, 2: 4}
QUALITY_TO_NAVSAT_STATUS = {0: -1, 1: 0, 2: 1, 3: 0, 4: 2, 5: 2, 6: 0}


@dataclass(frozen=True)
class BagTopics:
    """Topic names. rgb/depth/odometry are the original's (REFERENCE.md §5.5); the original
    read GNSS from a configurable NavSatFix topic and had no IMU topic: `/gnss/fix` and
    `/imu/data` are this project's defaults. `camera_info=None`: never read CameraInfo."""

    rgb: str = "/registered/rgb/image"
    depth: str = "/registered/depth/image"
    camera_info: str | None = "/registered/rgb/camera_info"
    odometry: str = "/odometry/filtered"
    gnss: str = "/gnss/fix"
    imu: str = "/imu/data"

    def __post_init__(self) -> None:
        names = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name == "camera_info":
                continue
            if not isinstance(value, str) or not value.strip() or any(c.isspace() for c in value):
                raise DataError(f"bag topic {f.name}: {value!r} is not a topic name (e.g. '/imu/data')")
            if value in names:
                raise DataError(f"bag topics {names[value]} and {f.name} are both {value!r}; each needs its own")
            names[value] = f.name

    @classmethod
    def from_mapping(cls, values: dict[str, str | None]) -> BagTopics:
        """From a dict (a TOML table, CLI options); unknown keys are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise DataError(f"bag topics: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**values)

    def for_stream(self, stream: str) -> dict[str, str]:
        """The topics one stream needs, role -> name."""
        return {"rgbd": {"rgb": self.rgb, "depth": self.depth}, "gnss": {"gnss": self.gnss},
                "imu": {"imu": self.imu}, "odometry": {"odometry": self.odometry}}[stream]


EXPECTED_TYPES = {"rgb": MSG_IMAGE, "depth": MSG_IMAGE, "camera_info": MSG_CAMERA_INFO, "gnss": MSG_NAVSATFIX,
                  "imu": MSG_IMU, "odometry": MSG_ODOMETRY}


# -- conversions shared with the writer (sim/rosbag_writer.py) ----------------------------------
def ns_to_s(ns: int) -> float:
    """Integer nanoseconds -> seconds: one correctly rounded division (exact int arithmetic first)."""
    return int(ns) / NS_PER_S


def stamp_to_ns(stamp: Any) -> int:
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def wrap_pi(a: float) -> float:
    """`a` itself when already in [-pi, pi); else wrapped into it."""
    if -math.pi <= a < math.pi:
        return a
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Yaw (rotation about z, CCW, ZYX convention) of a unit quaternion."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def orientation_sample(receipt_s: float, device_time_s: float | None, q_xyzw: tuple[float, float, float, float],
                       yaw_variance: float, yaw_offset_rad: float = 0.0, status: int = 3) -> Orientation:
    x, y, z, w = (float(v) for v in q_xyzw)
    yaw = yaw_from_quaternion(x, y, z, w)
    accuracy = math.sqrt(yaw_variance) if yaw_variance > 0 and math.isfinite(yaw_variance) else None
    return Orientation(receipt_s, device_time_s, (x, y, z, w), yaw, wrap_pi(yaw + yaw_offset_rad), accuracy, status)


def gnss_sample(receipt_s: float, device_time_s: float | None, status: int, lat: float, lon: float, alt: float,
                covariance: np.ndarray, covariance_type: int) -> GnssFix:
    quality = NAVSAT_STATUS_TO_QUALITY.get(int(status), 0)
    has_fix = quality > 0 and math.isfinite(lat) and math.isfinite(lon)
    lat_sd = lon_sd = None
    if has_fix and covariance_type != 0:  # COVARIANCE_TYPE_UNKNOWN
        east, north = float(covariance[0]), float(covariance[4])
        lon_sd = math.sqrt(east) if east >= 0 and math.isfinite(east) else None
        lat_sd = math.sqrt(north) if north >= 0 and math.isfinite(north) else None
    return GnssFix(receipt_s, device_time_s,
                   float(lat) if has_fix else None, float(lon) if has_fix else None,
                   float(alt) if has_fix and math.isfinite(alt) else None,
                   quality, 0, None, None, None, lat_sd, lon_sd, None)


def depth_m_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """32FC1 metres -> uint16 millimetres (nearest); NaN, inf, <= 0 and beyond 65.535 m -> 0."""
    mm = np.rint(depth_m.astype(np.float64) * 1000.0)
    bad = ~np.isfinite(mm) | (mm <= 0) | (mm > 65535)
    mm[bad] = 0
    return mm.astype(np.uint16)


# -- the reader ----------------------------------------------------------------------------------
@dataclass
class _Pending:
    msg: Any
    index: int
    log_ns: int


class BagReader:
    """An iterator over one bag's samples in receive-time order; validates the bag on creation.

    `streams`: which of "rgbd", "gnss", "imu", "odometry" to read. None: every stream whose
    topics are in the bag (at least one must be; `missing_streams` names the others); named
    streams must all be there. `bag_topics`: every topic of the bag -> its message type.
    `start_s` / `stop_s`: replay only messages received in [start_s, stop_s) seconds after the
    bag's first message (a seek; an image pair split by the boundary is dropped as unpaired).
    """

    def __init__(self, path: str | Path, topics: BagTopics | None = None, *, streams: Iterable[str] | None = None,
                 intrinsics: Intrinsics | None = None, imu_yaw_offset_rad: float = 0.0, imu_status: int = 3,
                 start_s: float | None = None, stop_s: float | None = None, max_pending_frames: int = 64) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.topics = topics or BagTopics()
        self.intrinsics = intrinsics
        self.imu_yaw_offset_rad = float(imu_yaw_offset_rad)
        self.imu_status = int(imu_status)
        self.max_pending_frames = int(max_pending_frames)
        for key, value in (("start_s", start_s), ("stop_s", stop_s)):
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise DataError(f"bag {self.path}: {key} must be a number of seconds >= 0 (got {value!r})")
        self._window_s = (start_s, stop_s)
        self._where = f"bag {self.path}"
        self._iter: Iterator | None = None
        _check_bag_dir(self.path)
        try:
            self._reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 -- rosbags' own errors, sqlite3's, broken-metadata KeyErrors
            raise DataError(f"{self._where}: cannot be read as a ROS 2 bag ({type(exc).__name__}: {exc}).") from None
        self._open = True
        try:
            self.bag_topics = {c.topic: c.msgtype for c in self._reader.connections}
            self.streams = self._choose_streams(streams)
            self.missing_streams = tuple(s for s in STREAMS if s not in self.streams)
            self._roles = self._check_types()
        except BaseException:
            self.close()
            raise
        self._stats = {"samples": {s: 0 for s in self.streams}, "unpaired_rgb": 0, "unpaired_depth": 0,
                       "intrinsics_sources": {}}

    # -- validation -----------------------------------------------------------------------------
    def _topic_list(self) -> str:
        if not self.bag_topics:
            return "the bag has no topics"
        return "the bag has: " + ", ".join(f"{t} ({m})" for t, m in sorted(self.bag_topics.items()))

    def _choose_streams(self, streams: Iterable[str] | None) -> tuple[str, ...]:
        if streams is not None:
            chosen = tuple(dict.fromkeys(streams))
            bad = [s for s in chosen if s not in STREAMS]
            if bad or not chosen:
                raise DataError(f"{self._where}: unknown stream(s) {', '.join(bad) or '(none)'}; "
                                f"choose from {', '.join(STREAMS)}")
            for s in chosen:
                missing = [f"{role} topic {name!r}" for role, name in self.topics.for_stream(s).items()
                           if name not in self.bag_topics]
                if missing:
                    raise DataError(f"{self._where}: no {' and no '.join(missing)} (stream {s}); "
                                    f"{self._topic_list()}. Set the topic names (BagTopics) to the bag's.")
            return chosen
        present = tuple(s for s in STREAMS if all(n in self.bag_topics for n in self.topics.for_stream(s).values()))
        if not present:
            wanted = ", ".join(f"{s}: {', '.join(self.topics.for_stream(s).values())}" for s in STREAMS)
            raise DataError(f"{self._where}: none of the configured topics are in it ({wanted}); "
                            f"{self._topic_list()}. Set the topic names (BagTopics) to the bag's.")
        return present

    def _check_types(self) -> dict[str, str]:
        roles = {}
        for s in self.streams:
            roles.update(self.topics.for_stream(s))
        if "rgbd" in self.streams and self.topics.camera_info and self.topics.camera_info in self.bag_topics:
            roles["camera_info"] = self.topics.camera_info
        for role, topic in roles.items():
            found = self.bag_topics[topic]
            if found != EXPECTED_TYPES[role]:
                raise DataError(f"{self._where}, topic {topic}: message type {found}, but the {role} topic must "
                                f"carry {EXPECTED_TYPES[role]}; {self._topic_list()}")
        return roles

    # -- iteration ------------------------------------------------------------------------------
    def __iter__(self) -> "BagReader":
        return self

    def __next__(self):
        if self._iter is None:
            self._iter = self._samples()
        return next(self._iter)

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._iter is not None:
            self._iter.close()
        if getattr(self, "_open", False):
            self._open = False
            self._reader.close()

    @property
    def start_ns(self) -> int:
        """Receive time of the bag's first message (any topic)."""
        return int(self._reader.start_time)

    def stats(self) -> dict[str, Any]:
        out = dict(self._stats)
        out["samples"] = dict(self._stats["samples"])
        out["intrinsics_sources"] = dict(self._stats["intrinsics_sources"])
        return out

    def _fail(self, topic: str, index: int, problem: str) -> DataError:
        return DataError(f"{self._where}, topic {topic}, message {index}: {problem}")

    def _deserialize(self, raw: bytes, connection, index: int):
        try:
            return self._reader.deserialize(raw, connection.msgtype)
        except Exception as exc:  # noqa: BLE001 -- any decode failure is this message's fault
            raise self._fail(connection.topic, index, f"cannot be decoded as {connection.msgtype} ({exc})") from None

    def _connections(self, topics: Iterable[str]):
        wanted = set(topics)
        return [c for c in self._reader.connections if c.topic in wanted]

    def _camera_infos(self) -> tuple[dict[int, tuple], list[tuple[int, tuple]]]:
        """CameraInfo by header stamp and in receive order: (width, height, fx, fy, cx, cy, source)."""
        by_stamp: dict[int, tuple] = {}
        ordered: list[tuple[int, tuple]] = []
        topic = self._roles.get("camera_info")
        if topic is None:
            return by_stamp, ordered
        for index, (conn, log_ns, raw) in enumerate(self._reader.messages(connections=self._connections([topic]))):
            msg = self._deserialize(raw, conn, index)
            k = np.asarray(msg.k, np.float64)
            if k.size != 9 or k[0] <= 0 or k[4] <= 0:  # an uncalibrated camera publishes K = 0
                continue
            info = (int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]),
                    f"camera_info {topic}", index)
            by_stamp[stamp_to_ns(msg.header.stamp)] = info
            ordered.append((int(log_ns), info))
        return by_stamp, ordered

    def _samples(self) -> Iterator:
        roles_by_topic = {t: r for r, t in self._roles.items() if r != "camera_info"}
        rgbd = "rgbd" in self.streams
        infos_by_stamp, infos_ordered = self._camera_infos() if rgbd else ({}, [])
        info_log = [ns for ns, _ in infos_ordered]
        pending: dict[str, OrderedDict[int, _Pending]] = {"rgb": OrderedDict(), "depth": OrderedDict()}
        counts = {t: 0 for t in roles_by_topic}
        frame_number = 0
        start_s, stop_s = self._window_s
        t0 = self.start_ns
        messages = self._reader.messages(connections=self._connections(roles_by_topic),
                                         start=None if start_s is None else t0 + round(start_s * 1e9),
                                         stop=None if stop_s is None else t0 + round(stop_s * 1e9))
        try:
            for conn, log_ns, raw in messages:
                topic = conn.topic
                role = roles_by_topic[topic]
                index = counts[topic]
                counts[topic] += 1
                msg = self._deserialize(raw, conn, index)
                receipt_s = ns_to_s(log_ns)
                stamp = stamp_to_ns(msg.header.stamp)
                if role in ("rgb", "depth"):
                    other = "depth" if role == "rgb" else "rgb"
                    mate = pending[other].pop(stamp, None)
                    if mate is None:
                        queue = pending[role]
                        queue[stamp] = _Pending(msg, index, int(log_ns))
                        if len(queue) > self.max_pending_frames:
                            queue.popitem(last=False)
                            self._stats[f"unpaired_{role}"] += 1
                        continue
                    here = _Pending(msg, index, int(log_ns))
                    rgb_p, depth_p = (here, mate) if role == "rgb" else (mate, here)
                    # Pairs complete in receive order, so older unmatched ones never will be: drop them.
                    for r, p in (("rgb", rgb_p), ("depth", depth_p)):
                        q = pending[r]
                        while q and next(iter(q.values())).log_ns < p.log_ns and next(iter(q)) < stamp:
                            q.popitem(last=False)
                            self._stats[f"unpaired_{r}"] += 1
                    intr = self._intrinsics_for(stamp, int(log_ns), rgb_p, infos_by_stamp, infos_ordered, info_log)
                    sample = self._frame(receipt_s, ns_to_s(stamp), frame_number, rgb_p, depth_p, intr)
                    frame_number += 1
                    self._stats["samples"]["rgbd"] += 1
                    yield sample
                    continue
                if role == "gnss":
                    sample = gnss_sample(receipt_s, ns_to_s(stamp), msg.status.status, float(msg.latitude),
                                         float(msg.longitude), float(msg.altitude),
                                         np.asarray(msg.position_covariance, np.float64),
                                         int(msg.position_covariance_type))
                elif role == "imu":
                    cov = np.asarray(msg.orientation_covariance, np.float64)
                    if cov.size == 9 and cov[0] == -1.0:
                        raise self._fail(topic, index, "the Imu message carries no orientation "
                                                       "(orientation_covariance[0] = -1)")
                    o = msg.orientation
                    sample = orientation_sample(receipt_s, ns_to_s(stamp), (o.x, o.y, o.z, o.w),
                                                float(cov[8]) if cov.size == 9 else 0.0,
                                                self.imu_yaw_offset_rad, self.imu_status)
                else:
                    tw = msg.twist.twist
                    sample = WheelOdometry(receipt_s, ns_to_s(stamp), float(tw.linear.x), float(tw.angular.z))
                self._stats["samples"][role] += 1  # these roles are named as their streams
                yield sample
        finally:
            self._stats["unpaired_rgb"] += len(pending["rgb"])
            self._stats["unpaired_depth"] += len(pending["depth"])
            pending["rgb"].clear()
            pending["depth"].clear()

    def _intrinsics_for(self, stamp: int, log_ns: int, rgb: _Pending, by_stamp, ordered, log_list) -> tuple:
        info = by_stamp.get(stamp)
        if info is None and ordered:
            import bisect

            k = bisect.bisect_right(log_list, log_ns) - 1
            info = ordered[max(k, 0)][1]
        w, h = int(rgb.msg.width), int(rgb.msg.height)
        if info is not None:
            if (info[0], info[1]) != (w, h):
                raise self._fail(self.topics.rgb, rgb.index, f"the image is {w}x{h} but CameraInfo message {info[7]} "
                                                             f"on {self.topics.camera_info} is {info[0]}x{info[1]}")
            source = info[6]
            values = info[2:6]
        else:
            intr = self.intrinsics
            if intr is None:
                from seetree_appliance.perception.width.geometry import preset_for

                intr = preset_for(w, h)
                if intr is None:
                    raise self._fail(self.topics.rgb, rgb.index,
                                     f"no CameraInfo (topic {self.topics.camera_info}) and no D435 preset for "
                                     f"{w}x{h} frames; pass intrinsics=")
            elif (intr.width_px, intr.height_px) != (w, h):
                raise self._fail(self.topics.rgb, rgb.index, f"the image is {w}x{h} but the configured intrinsics "
                                                             f"are {intr.width_px}x{intr.height_px}")
            source = intr.source
            values = (float(intr.fx_px), float(intr.fy_px), float(intr.cx_px), float(intr.cy_px))
        sources = self._stats["intrinsics_sources"]
        sources[source] = sources.get(source, 0) + 1
        return values

    def _image(self, p: _Pending, topic: str, kind: str) -> np.ndarray:
        m = p.msg
        enc = str(m.encoding)
        h, w, step = int(m.height), int(m.width), int(m.step)
        allowed = RGB_ENCODINGS if kind == "rgb" else DEPTH_ENCODINGS
        if enc not in allowed:
            raise self._fail(topic, p.index, f"{kind} encoding {enc!r} is not supported (use {', '.join(allowed)})")
        if h < 1 or w < 1:
            raise self._fail(topic, p.index, f"empty {w}x{h} image")
        bpp = {"rgb8": 3, "bgr8": 3, "16UC1": 2, "mono16": 2, "32FC1": 4}[enc]
        data = np.asarray(m.data, np.uint8).reshape(-1)
        if step < w * bpp or data.size != step * h:
            raise self._fail(topic, p.index, f"{enc} image {w}x{h}: step {step} and {data.size} data bytes do not "
                                             f"fit (need step >= {w * bpp} and step x height bytes)")
        rows = data.reshape(h, step)[:, :w * bpp]
        if kind == "rgb":
            img = rows.reshape(h, w, 3)
            return np.ascontiguousarray(img[..., ::-1] if enc == "bgr8" else img)
        order = ">" if int(m.is_bigendian) else "<"
        if bpp == 2:
            return np.ascontiguousarray(rows).view(f"{order}u2").reshape(h, w).astype(np.uint16)
        return depth_m_to_mm(np.ascontiguousarray(rows).view(f"{order}f4").reshape(h, w))

    def _frame(self, receipt_s: float, device_s: float, number: int, rgb_p: _Pending, depth_p: _Pending,
               intr: tuple) -> RgbdFrame:
        rgb = self._image(rgb_p, self.topics.rgb, "rgb")
        depth = self._image(depth_p, self.topics.depth, "depth")
        if rgb.shape[:2] != depth.shape:
            raise self._fail(self.topics.depth, depth_p.index,
                             f"depth is {depth.shape[1]}x{depth.shape[0]} but the colour image with the same stamp "
                             f"(topic {self.topics.rgb}, message {rgb_p.index}) is {rgb.shape[1]}x{rgb.shape[0]}; "
                             "replay needs depth registered to colour")
        fx, fy, cx, cy = intr
        return RgbdFrame(receipt_s, device_s, number, frozen_array(rgb), frozen_array(depth), DEPTH_SCALE_M_PER_UNIT,
                         fx, fy, cx, cy)


def _check_bag_dir(path: Path) -> None:
    where = f"bag {path}"
    if not path.exists():
        raise DataError(f"{where}: no such directory.")
    if not path.is_dir():
        hint = (" Pass the bag's directory, not a file inside it." if path.suffix in (".db3", ".yaml", ".mcap")
                else " ROS 1 .bag files are not supported." if path.suffix == ".bag" else "")
        raise DataError(f"{where}: not a ROS 2 bag (a bag is a directory with metadata.yaml and a .db3 file).{hint}")
    if not (path / "metadata.yaml").is_file():
        raise DataError(f"{where}: not a ROS 2 bag: no metadata.yaml in the directory (a bag is a directory with "
                        "metadata.yaml and a .db3 file, as `ros2 bag record` writes it).")


def read_bag(path: str | Path, topics: BagTopics | None = None, **options) -> BagReader:
    """The samples of the bag at `path` in receive-time order (see BagReader for `options`)."""
    return BagReader(path, topics, **options)


# -- a SensorSource ------------------------------------------------------------------------------
class BagReplaySource:
    """Replays one stream of a bag through the SensorSource contract (open / read / close).

    `speed`: 1.0 replays at the recorded pace (the receive times), 2.0 twice as fast, None as
    fast as `read` is called. `start_at_s`: the clock reading at which the bag's first message
    (any topic) is due; sources of one bag given the same value stay in step. Default: open time.
    `restamp`: replace `receipt_s` by the clock at delivery (for a live pipeline); by default
    the bag's receive times are kept, bit for bit. At the end of the bag `read` waits its
    timeout and returns None; `finished` turns True.
    """

    def __init__(self, path: str | Path, stream: str, topics: BagTopics | None = None, *, speed: float | None = 1.0,
                 start_at_s: float | None = None, restamp: bool = False,
                 sleep: Callable[[float], None] = time.sleep, **reader_options) -> None:
        if stream not in STREAMS:
            raise DataError(f"bag replay: unknown stream {stream!r}; choose from {', '.join(STREAMS)}")
        if speed is not None and not (speed > 0 and math.isfinite(speed)):
            raise DataError(f"bag replay: speed must be > 0 or None for as fast as possible (got {speed!r})")
        self.path = Path(path)
        self.stream = stream
        self.topics = topics or BagTopics()
        self.name = f"bag {self.path} ({stream})"
        self.speed = speed
        self.start_at_s = start_at_s
        self.restamp = restamp
        self._sleep = sleep
        self._options = reader_options
        self._reader: BagReader | None = None
        self._clock: Callable[[], float] = time.monotonic
        self._t0_clock = 0.0
        self._t0_bag = 0.0
        self._next = None
        self.finished = False
        self.replayed = 0

    def open(self, clock: Callable[[], float]) -> None:
        self.close()
        try:
            self._reader = BagReader(self.path, self.topics, streams=(self.stream,), **self._options)
        except DataError as exc:
            raise DeviceError(self.name, str(exc).rstrip("."), hint="Check the bag path and the topic names.") from None
        self._clock = clock
        self._t0_clock = clock() if self.start_at_s is None else float(self.start_at_s)
        self._t0_bag = ns_to_s(self._reader.start_ns)
        self._next = None
        self.finished = False

    def read(self, timeout_s: float):
        if self._reader is None:
            raise DeviceError(self.name, "read before open")
        if self._next is None and not self.finished:
            try:
                self._next = next(self._reader)
            except StopIteration:
                self.finished = True
            except DataError as exc:
                raise DeviceError(self.name, str(exc).rstrip(".")) from None
        if self.finished:
            self._sleep(max(timeout_s, 0.0))
            return None
        sample = self._next
        if self.speed is not None:
            due = self._t0_clock + (sample.receipt_s - self._t0_bag) / self.speed
            wait = due - self._clock()
            if wait > timeout_s:
                self._sleep(max(timeout_s, 0.0))
                return None
            if wait > 0:
                self._sleep(wait)
        self._next = None
        self.replayed += 1
        if self.restamp:
            sample = replace(sample, receipt_s=self._clock())
        return sample

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"replayed": self.replayed, "finished": self.finished}
        if self._reader is not None:
            reader_stats = self._reader.stats()
            out["unpaired_rgb"] = reader_stats["unpaired_rgb"]
            out["unpaired_depth"] = reader_stats["unpaired_depth"]
            out["intrinsics_sources"] = reader_stats["intrinsics_sources"]
        return out
