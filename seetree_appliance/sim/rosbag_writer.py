"""Write a simulated drive as a ROS 2 bag, the way the original system recorded its drives.

    summary = write_bag("runs/sim_bag", sim, max_frames=20)      # sim: sim.run.simulate_run(...)
    for sample in read_bag("runs/sim_bag"): ...                   # sensors/rosbag_replay.py

One sqlite3 (.db3) rosbag2 bag (format version 8, the oldest `rosbags` writes), typestore
ROS2_HUMBLE, with:

- colour (`bgr8` as the original, or `rgb8`) and depth (`16UC1` mm, or `32FC1` m with NaN
  for no data) `sensor_msgs/Image`s rendered by sim/render at each camera frame's true camera
  pose, the two of a pair with identical header stamps, plus a `sensor_msgs/CameraInfo` per
  frame (unless `camera_info=False`);
- `sensor_msgs/NavSatFix` at the GNSS rate (the simulator's lon/lat, float64 as they are);
- `sensor_msgs/Imu` at the IMU rate (orientation only: a yaw quaternion; the angular
  velocity and acceleration covariances are -1, "not provided");
- `nav_msgs/Odometry` at the wheel rate (twist = the wheel speed and yaw rate; pose = those
  integrated from the start).

Times: simulator time t (s) becomes the header stamp `start_ns + round(t * 1e9)` and the
receive (log) time the stamp plus a per-stream latency (`latency_s`), both integers of ns.

The write is atomic: everything goes into a hidden temporary directory beside `path`,
renamed to `path` only once the bag is complete, so an interrupted write leaves no half bag.
With `return_samples=True` the summary holds the samples a replay must give back (the
drivers' sample types, in receive-time order): tests compare them field by field.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.sensors.rosbag_replay import (
    DEPTH_SCALE_M_PER_UNIT,
    MSG_CAMERA_INFO,
    MSG_IMAGE,
    MSG_IMU,
    MSG_NAVSATFIX,
    MSG_ODOMETRY,
    QUALITY_TO_NAVSAT_STATUS,
    BagTopics,
    gnss_sample,
    ns_to_s,
    orientation_sample,
)
from seetree_appliance.sensors.samples import RgbdFrame, WheelOdometry, frozen_array
from seetree_appliance.sim.run import SimRun

DEFAULT_START_NS = 1_695_211_200 * 1_000_000_000  # 2023-09-20 12:00 UTC: the season of the original's recordings
DEFAULT_LATENCY_S = {"rgb": 0.030, "depth": 0.0301, "gnss": 0.060, "imu": 0.002, "odometry": 0.001}
FRAME_ID = {"camera": "camera_color_optical_frame", "gnss": "gnss_link", "imu": "imu_link", "odom": "odom",
            "base": "base_link"}
BAG_VERSION = 8


@dataclass
class BagWriteSummary:
    path: Path
    messages: dict[str, int]          # topic -> messages written
    frames: int
    start_ns: int                     # first and last receive times
    end_ns: int
    intrinsics: tuple[int, int, float, float, float, float]  # width, height, fx, fy, cx, cy of the frames
    samples: list | None = field(default=None, repr=False)   # with return_samples=True


def _stamp_ns(start_ns: int, t_s: float) -> int:
    return int(start_ns) + round(float(t_s) * 1e9)


class _Msgs:
    """ROS 2 Humble message constructors."""

    def __init__(self):
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        t = self.ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.Image, self.CameraInfo, self.Roi = t[MSG_IMAGE], t[MSG_CAMERA_INFO], t["sensor_msgs/msg/RegionOfInterest"]
        self.NavSatFix, self.NavSatStatus = t[MSG_NAVSATFIX], t["sensor_msgs/msg/NavSatStatus"]
        self.Imu, self.Odometry = t[MSG_IMU], t[MSG_ODOMETRY]
        self.Quaternion, self.Vector3 = t["geometry_msgs/msg/Quaternion"], t["geometry_msgs/msg/Vector3"]
        self.Point, self.Pose = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Pose"]
        self.Twist = t["geometry_msgs/msg/Twist"]
        self.PoseCov = t["geometry_msgs/msg/PoseWithCovariance"]
        self.TwistCov = t["geometry_msgs/msg/TwistWithCovariance"]

    def header(self, stamp_ns: int, frame_id: str):
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return self.Header(stamp=self.Time(sec=sec, nanosec=nanosec), frame_id=frame_id)

    def serialize(self, msg) -> bytes:
        return self.ts.serialize_cdr(msg, msg.__msgtype__)

    def image(self, stamp_ns: int, array: np.ndarray, encoding: str):
        h, w = array.shape[:2]
        data = np.ascontiguousarray(array)
        step = data.strides[0]
        return self.Image(header=self.header(stamp_ns, FRAME_ID["camera"]), height=h, width=w, encoding=encoding,
                          is_bigendian=0, step=step, data=data.view(np.uint8).reshape(-1))

    def camera_info(self, stamp_ns: int, w: int, h: int, fx: float, fy: float, cx: float, cy: float):
        k = np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], np.float64)
        p = np.array([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0], np.float64)
        return self.CameraInfo(header=self.header(stamp_ns, FRAME_ID["camera"]), height=h, width=w,
                               distortion_model="plumb_bob", d=np.zeros(5, np.float64), k=k,
                               r=np.eye(3, dtype=np.float64).reshape(-1), p=p, binning_x=0, binning_y=0,
                               roi=self.Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))

    def quaternion_yaw(self, yaw: float):
        return self.Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def write_bag(path: str | Path, sim: SimRun, *, topics: BagTopics | None = None, render_config=None, scene=None,
              scene_seed: int = 0, frame_seed: int = 0, max_frames: int | None = None,
              duration_s: float | None = None, start_ns: int = DEFAULT_START_NS,
              latency_s: dict[str, float] | None = None, rgb_encoding: str = "bgr8", depth_encoding: str = "16UC1",
              camera_info: bool = True, altitude_m: float | None = None, imu_yaw_offset_rad: float = 0.0,
              overwrite: bool = False, return_samples: bool = False,
              progress: Callable[[int], None] | None = None) -> BagWriteSummary:
    """Write `sim` (its first `duration_s` seconds, at most `max_frames` camera frames) as a bag at `path`.

    `render_config` (sim.render.RenderConfig, default the 848x480 D435 preset, "sun" light, the
    sim's depth noise) and `scene` (default Scene.from_world(sim.world, rng([scene_seed, 11])))
    decide the frames; frame k is rendered with seed (frame_seed * 1000003 + k) & 0x7FFFFFFF.
    A CameraInfo goes with each frame unless `camera_info=False` or `topics.camera_info` is None.
    `altitude_m`: NavSatFix altitude (None: NaN, "no altitude", as the simulator has none).
    `imu_yaw_offset_rad`: the IMU's yaw is the map heading minus this (a replay with the same
    offset gives the map heading back). `latency_s`: receive time minus stamp per stream
    ("rgb", "depth", "gnss", "imu", "odometry").
    """
    from rosbags.rosbag2 import Writer

    from seetree_appliance.sim.render.config import RenderConfig
    from seetree_appliance.sim.render.renderer import CameraPose, Renderer
    from seetree_appliance.sim.render.scene import Scene
    from seetree_appliance.sim.sensors import camera_poses

    topics = topics or BagTopics()
    if rgb_encoding not in ("bgr8", "rgb8"):
        raise DataError(f"write_bag: rgb_encoding must be 'bgr8' or 'rgb8' (got {rgb_encoding!r})")
    if depth_encoding not in ("16UC1", "32FC1"):
        raise DataError(f"write_bag: depth_encoding must be '16UC1' or '32FC1' (got {depth_encoding!r})")
    if max_frames is not None and max_frames < 0:
        raise DataError(f"write_bag: max_frames must be >= 0 (got {max_frames})")
    latency = dict(DEFAULT_LATENCY_S)
    for key, value in (latency_s or {}).items():
        if key not in latency:
            raise DataError(f"write_bag: unknown latency stream {key!r}; known: {', '.join(latency)}")
        if not (value >= 0 and math.isfinite(value)):
            raise DataError(f"write_bag: latency {key} must be >= 0 s (got {value!r})")
        latency[key] = float(value)
    lat_ns = {k: round(v * 1e9) for k, v in latency.items()}
    path = Path(path)
    if path.exists() and not overwrite:
        raise DataError(f"bag {path}: already exists; remove it or pass overwrite=True.")
    if not path.parent.is_dir():
        raise DataError(f"bag {path}: the directory {path.parent} does not exist.")

    t_end = math.inf if duration_s is None else float(duration_s)
    cam = sim.config.camera
    cfg = render_config or RenderConfig.from_presets("848x480", "sun", cam)
    intr = cfg.intrinsics
    w_px, h_px = int(intr.width_px), int(intr.height_px)
    fx, fy, cx, cy = float(intr.fx_px), float(intr.fy_px), float(intr.cx_px), float(intr.cy_px)
    frame_t = np.asarray(sim.frames.t_s, float)
    n_frames = int(np.count_nonzero(frame_t <= t_end))
    if max_frames is not None:
        n_frames = min(n_frames, int(max_frames))
    frame_t = frame_t[:n_frames]
    renderer = None
    poses = None
    if n_frames:
        if scene is None:
            scene = Scene.from_world(sim.world, np.random.default_rng([scene_seed, 11]))
        renderer = Renderer(scene, cfg)
        p = camera_poses(sim.truth, frame_t, cam)
        poses = np.column_stack([p["cam_x_m"], p["cam_y_m"], p["cam_yaw_rad"]])

    def window(t):
        t = np.asarray(t, float)
        return int(np.count_nonzero(t <= t_end))

    n_gnss, n_imu, n_wheel = window(sim.gnss.t_s), window(sim.imu.t_s), window(sim.wheel.t_s)
    gnss_sd = math.hypot(sim.config.gnss.offset_sd_m, sim.config.gnss.noise_sd_m)

    # Every message as (receive ns, order, stream, index): written in receive order.
    events: list[tuple[int, int, str, int]] = []
    for k, t in enumerate(frame_t):
        s = _stamp_ns(start_ns, t)
        events.append((s + lat_ns["rgb"], 0, "rgb", k))
        events.append((s + lat_ns["depth"], 1, "depth", k))
    for k in range(n_gnss):
        events.append((_stamp_ns(start_ns, sim.gnss.t_s[k]) + lat_ns["gnss"], 2, "gnss", k))
    for k in range(n_imu):
        events.append((_stamp_ns(start_ns, sim.imu.t_s[k]) + lat_ns["imu"], 3, "imu", k))
    for k in range(n_wheel):
        events.append((_stamp_ns(start_ns, sim.wheel.t_s[k]) + lat_ns["odometry"], 4, "odometry", k))
    ordered = sorted(events)
    if not ordered:
        raise DataError("write_bag: nothing to write (no samples within duration_s / max_frames)")

    # Wheel pose: the reported speed and yaw rate integrated (what a wheel-odometry node publishes).
    wt = np.asarray(sim.wheel.t_s[:n_wheel], float)
    wv = np.asarray(sim.wheel.v_mps[:n_wheel], float)
    ww = np.asarray(sim.wheel.yaw_rate_rps[:n_wheel], float)
    dt = np.diff(wt, prepend=wt[:1])
    th = np.cumsum(np.concatenate([[0.0], ww[:-1] * dt[1:]])) if n_wheel else np.zeros(0)
    px = np.cumsum(np.concatenate([[0.0], wv[:-1] * np.cos(th[:-1]) * dt[1:]])) if n_wheel else np.zeros(0)
    py = np.cumsum(np.concatenate([[0.0], wv[:-1] * np.sin(th[:-1]) * dt[1:]])) if n_wheel else np.zeros(0)

    m = _Msgs()
    samples: list | None = [] if return_samples else None
    info_topic = topics.camera_info if camera_info else None
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{path.name}.partial-", dir=path.parent))
    tmp_bag = tmp_root / path.name
    try:
        with Writer(tmp_bag, version=BAG_VERSION) as writer:
            conns = {}
            for stream, topic, msgtype in (("rgb", topics.rgb, MSG_IMAGE), ("depth", topics.depth, MSG_IMAGE),
                                           ("gnss", topics.gnss, MSG_NAVSATFIX), ("imu", topics.imu, MSG_IMU),
                                           ("odometry", topics.odometry, MSG_ODOMETRY)):
                if stream in ("rgb", "depth") and not n_frames:
                    continue
                conns[stream] = writer.add_connection(topic, msgtype, typestore=m.ts)
            if info_topic and n_frames:
                conns["camera_info"] = writer.add_connection(info_topic, MSG_CAMERA_INFO, typestore=m.ts)
            counts = {c.topic: 0 for c in conns.values()}

            def put(stream: str, log_ns: int, msg) -> None:
                writer.write(conns[stream], log_ns, m.serialize(msg))
                counts[conns[stream].topic] += 1

            rendered: dict[int, list] = {}  # frame k -> [rgb, depth_mm, images of it written]
            for log_ns, _, stream, k in ordered:
                if stream in ("rgb", "depth"):
                    stamp = _stamp_ns(start_ns, frame_t[k])
                    if k not in rendered:
                        frame = renderer.render(CameraPose(*poses[k]),
                                                frame_seed=(frame_seed * 1_000_003 + k) & 0x7FFFFFFF)
                        rendered[k] = [np.ascontiguousarray(frame.bgr[..., ::-1]), frame.depth_mm, 0, frame.bgr]
                    entry = rendered[k]
                    rgb, depth_mm = entry[0], entry[1]
                    if stream == "rgb":
                        put("rgb", log_ns, m.image(stamp, entry[3] if rgb_encoding == "bgr8" else rgb, rgb_encoding))
                        if "camera_info" in conns:
                            put("camera_info", log_ns, m.camera_info(stamp, w_px, h_px, fx, fy, cx, cy))
                    elif depth_encoding == "16UC1":
                        put("depth", log_ns, m.image(stamp, depth_mm.astype("<u2"), "16UC1"))
                    else:
                        metres = (depth_mm.astype(np.float64) / 1000.0).astype("<f4")
                        metres[depth_mm == 0] = np.nan
                        put("depth", log_ns, m.image(stamp, metres, "32FC1"))
                    entry[2] += 1
                    if entry[2] == 2:  # the pair is complete at the later of its two receive times
                        del rendered[k]
                        if samples is not None:
                            samples.append(RgbdFrame(ns_to_s(log_ns), ns_to_s(stamp), k, frozen_array(rgb),
                                                     frozen_array(np.array(depth_mm, np.uint16)),
                                                     DEPTH_SCALE_M_PER_UNIT, fx, fy, cx, cy))
                        if progress is not None:
                            progress(k + 1)
                elif stream == "gnss":
                    g = sim.gnss
                    stamp = _stamp_ns(start_ns, g.t_s[k])
                    status = QUALITY_TO_NAVSAT_STATUS.get(int(g.fix_quality[k]), 0)
                    lat, lon = float(g.lat_deg[k]), float(g.lon_deg[k])
                    if status < 0:
                        lat = lon = math.nan
                    alt = math.nan if altitude_m is None else float(altitude_m)
                    var = gnss_sd * gnss_sd
                    cov = np.array([var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, 4.0 * var], np.float64)
                    put("gnss", log_ns, m.NavSatFix(header=m.header(stamp, FRAME_ID["gnss"]),
                                                    status=m.NavSatStatus(status=status, service=1),
                                                    latitude=lat, longitude=lon, altitude=alt,
                                                    position_covariance=cov, position_covariance_type=2))
                    if samples is not None:
                        samples.append(gnss_sample(ns_to_s(log_ns), ns_to_s(stamp), status, lat, lon, alt, cov, 2))
                elif stream == "imu":
                    im = sim.imu
                    stamp = _stamp_ns(start_ns, im.t_s[k])
                    q = m.quaternion_yaw(float(im.yaw_rad[k]) - imu_yaw_offset_rad)
                    var = float(im.accuracy_rad[k]) ** 2
                    cov = np.array([var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var], np.float64)
                    unknown = np.array([-1.0] + [0.0] * 8, np.float64)
                    put("imu", log_ns, m.Imu(header=m.header(stamp, FRAME_ID["imu"]), orientation=q,
                                             orientation_covariance=cov,
                                             angular_velocity=m.Vector3(x=0.0, y=0.0, z=0.0),
                                             angular_velocity_covariance=unknown,
                                             linear_acceleration=m.Vector3(x=0.0, y=0.0, z=0.0),
                                             linear_acceleration_covariance=unknown.copy()))
                    if samples is not None:
                        samples.append(orientation_sample(ns_to_s(log_ns), ns_to_s(stamp), (q.x, q.y, q.z, q.w),
                                                          var, imu_yaw_offset_rad))
                else:
                    stamp = _stamp_ns(start_ns, wt[k])
                    pose = m.Pose(position=m.Point(x=float(px[k]), y=float(py[k]), z=0.0),
                                  orientation=m.quaternion_yaw(float(th[k])))
                    twist = m.Twist(linear=m.Vector3(x=float(wv[k]), y=0.0, z=0.0),
                                    angular=m.Vector3(x=0.0, y=0.0, z=float(ww[k])))
                    put("odometry", log_ns, m.Odometry(header=m.header(stamp, FRAME_ID["odom"]),
                                                       child_frame_id=FRAME_ID["base"],
                                                       pose=m.PoseCov(pose=pose, covariance=np.zeros(36)),
                                                       twist=m.TwistCov(twist=twist, covariance=np.zeros(36))))
                    if samples is not None:
                        samples.append(WheelOdometry(ns_to_s(log_ns), ns_to_s(stamp), float(wv[k]), float(ww[k])))
        if path.exists():  # overwrite: move the old bag aside first, so `path` is never half-written
            trash = tmp_root / ".old"
            os.rename(path, trash)
        os.rename(tmp_bag, path)
    except OSError as exc:
        raise DataError(f"bag {path}: could not write it ({exc.strerror or exc}).") from None
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return BagWriteSummary(path, counts, n_frames, ordered[0][0], ordered[-1][0], (w_px, h_px, fx, fy, cx, cy),
                           samples)
