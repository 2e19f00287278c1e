"""ROS 2 bag replay: a bag written from the simulator replays through the drivers' samples bit-exactly."""

from __future__ import annotations

import dataclasses
import math
import os
import threading

import numpy as np
import pytest
from conftest import make_block_map

from seetree_appliance.errors import DataError, DeviceError
from seetree_appliance.perception.width.geometry import D435_COLOUR_848x480, Intrinsics
from seetree_appliance.sensors.rosbag_replay import (
    MSG_CAMERA_INFO,
    MSG_IMAGE,
    MSG_IMU,
    MSG_NAVSATFIX,
    BagReader,
    BagReplaySource,
    BagTopics,
    depth_m_to_mm,
    ns_to_s,
    read_bag,
)
from seetree_appliance.sensors.samples import (
    GnssFix,
    Orientation,
    RgbdFrame,
    WheelOdometry,
)
from seetree_appliance.sensors.thread import SensorThread
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.render.config import RenderConfig
from seetree_appliance.sim.render.renderer import CameraPose, Renderer
from seetree_appliance.sim.render.scene import Scene
from seetree_appliance.sim.rosbag_writer import (
    DEFAULT_LATENCY_S,
    DEFAULT_START_NS,
    _Msgs,
    write_bag,
)
from seetree_appliance.sim.run import simulate_run
from seetree_appliance.sim.sensors import camera_poses
from seetree_appliance.sim.trajectory import row_traversal
from seetree_appliance.sim.world import World

DURATION_S = 3.0
FRAMES = 6
ORIGINAL_STYLE_TOPICS = BagTopics(rgb="/camera/camera/color/image_raw",
                                  depth="/camera/camera/aligned_depth_to_color/image_raw",
                                  camera_info="/camera/camera/color/camera_info", odometry="/husky/odom",
                                  gnss="/fix", imu="/bno085/imu")


def _half_size_render_config(cam) -> RenderConfig:
    rc = RenderConfig.from_presets("848x480", "sun", cam)
    return dataclasses.replace(rc, intrinsics=rc.intrinsics.scaled(0.5))  # 424x240: a small, fast bag


@pytest.fixture(scope="module")
def drive():
    orchard_map = make_block_map(rows=3, trees_per_row=10, tree_spacing_m=1.2, post_every=5)
    cfg = SimConfig.default()
    world = World.from_map(orchard_map, cfg, np.random.default_rng(1))
    sim = simulate_run(world, row_traversal(world, 1, 1, np.random.default_rng(2)), cfg, np.random.default_rng(3))
    return sim


@pytest.fixture(scope="module")
def bag(drive, tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "sim_drive"
    summary = write_bag(path, drive, render_config=_half_size_render_config(drive.config.camera),
                        max_frames=FRAMES, duration_s=DURATION_S, altitude_m=152.25, return_samples=True)
    return path, summary


# -- bit-exact comparison ----------------------------------------------------------------------
def _identical(a, b) -> bool:
    """Same type and same bits: arrays by dtype, shape and bytes; floats by their hex (so 0.0 != -0.0)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, float):
        return a.hex() == b.hex()
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_identical(x, y) for x, y in zip(a, b))
    return a == b


def _assert_samples_identical(got: list, expected: list) -> None:
    assert len(got) == len(expected)
    for i, (g, e) in enumerate(zip(got, expected)):
        assert type(g) is type(e), f"sample {i}: {type(g).__name__} != {type(e).__name__}"
        for f in dataclasses.fields(e):
            assert _identical(getattr(g, f.name), getattr(e, f.name)), \
                f"sample {i} ({type(e).__name__}) field {f.name}: {getattr(g, f.name)!r} != {getattr(e, f.name)!r}"


def _by_type(samples: list) -> dict[type, list]:
    out: dict[type, list] = {RgbdFrame: [], GnssFix: [], Orientation: [], WheelOdometry: []}
    for s in samples:
        out[type(s)].append(s)
    return out


# -- the round trip ----------------------------------------------------------------------------
def test_a_simulated_bag_replays_bit_exactly(bag):
    path, summary = bag
    got = list(read_bag(path))
    expected = summary.samples
    # Every stream, sample by sample, field by field, bit for bit.
    g, e = _by_type(got), _by_type(expected)
    for kind in e:
        assert len(e[kind]) > 0
        _assert_samples_identical(g[kind], e[kind])
    # Receive-time order overall, and the same multiset of samples.
    receipts = [s.receipt_s for s in got]
    assert receipts == sorted(receipts)
    assert len(got) == len(expected) == sum(summary.messages.values()) - 2 * FRAMES  # rgb+depth+info -> 1 frame
    assert summary.messages["/registered/rgb/camera_info"] == FRAMES
    # Arrays come out read-only, as the drivers hand them off.
    frame = g[RgbdFrame][0]
    assert not frame.rgb.flags.writeable and not frame.depth_mm.flags.writeable
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (240, 424, 3) and frame.depth_mm.dtype == np.uint16


def test_the_replay_carries_the_simulators_values(drive, bag):
    """Independently of the writer's own sample list: against the simulator and the renderer."""
    path, _ = bag
    with read_bag(path) as reader:
        g = _by_type(list(reader))
        stats = reader.stats()
    assert stats["intrinsics_sources"] == {"camera_info /registered/rgb/camera_info": FRAMES}
    assert stats["unpaired_rgb"] == stats["unpaired_depth"] == 0
    start = DEFAULT_START_NS

    def stamp(t):
        return ns_to_s(start + round(t * 1e9))

    # Wheel odometry: float64 in, float64 out.
    w = drive.wheel
    odo = g[WheelOdometry]
    n = len(odo)
    assert n == np.count_nonzero(w.t_s <= DURATION_S)
    assert [o.speed_mps for o in odo] == list(w.v_mps[:n])
    assert [o.yaw_rate_rps for o in odo] == list(w.yaw_rate_rps[:n])
    assert [o.device_time_s for o in odo] == [stamp(t) for t in w.t_s[:n]]
    lat = round(DEFAULT_LATENCY_S["odometry"] * 1e9)
    assert [o.receipt_s for o in odo] == [ns_to_s(start + round(t * 1e9) + lat) for t in w.t_s[:n]]
    assert abs(odo[-1].device_time_s - (start / 1e9 + w.t_s[n - 1])) < 1e-6
    # GNSS: lat/lon exactly the simulator's; the covariance gives its per-axis SD back exactly.
    gn = drive.gnss
    fixes = g[GnssFix]
    n = len(fixes)
    assert [f.lat_deg for f in fixes] == list(gn.lat_deg[:n]) and [f.lon_deg for f in fixes] == list(gn.lon_deg[:n])
    sd = math.hypot(drive.config.gnss.offset_sd_m, drive.config.gnss.noise_sd_m)
    assert all(f.lat_sd_m == sd and f.lon_sd_m == sd for f in fixes)
    assert all(f.fix_quality == 1 and f.altitude_m == 152.25 for f in fixes)
    assert all(f.satellites == 0 and f.hdop is None and f.speed_mps is None for f in fixes)  # not in NavSatFix
    # IMU: yaw via a quaternion and back, to a few ulp; the accuracy exactly.
    im = drive.imu
    ori = g[Orientation]
    n = len(ori)
    assert np.max(np.abs(np.array([o.yaw_rad for o in ori]) - im.yaw_rad[:n])) < 1e-12
    assert [o.heading_map_rad for o in ori] == [o.yaw_rad for o in ori]  # no offset configured
    assert [o.accuracy_rad for o in ori] == list(im.accuracy_rad[:n])
    assert all(o.quaternion_ijkr[:2] == (0.0, 0.0) and o.status == 3 for o in ori)
    # Frames: the renderer's pixels at the true camera poses, the configured intrinsics.
    frames = g[RgbdFrame]
    rc = _half_size_render_config(drive.config.camera)
    scene = Scene.from_world(drive.world, np.random.default_rng([0, 11]))
    poses = camera_poses(drive.truth, np.asarray(drive.frames.t_s[:FRAMES]), drive.config.camera)
    renderer = Renderer(scene, rc)
    for k in (0, FRAMES - 1):
        ref = renderer.render(CameraPose(poses["cam_x_m"][k], poses["cam_y_m"][k], poses["cam_yaw_rad"][k]),
                              frame_seed=k)
        assert np.array_equal(frames[k].rgb, ref.bgr[..., ::-1]) and np.array_equal(frames[k].depth_mm, ref.depth_mm)
    assert [f.frame_number for f in frames] == list(range(FRAMES))
    assert [f.device_time_s for f in frames] == [stamp(t) for t in drive.frames.t_s[:FRAMES]]
    intr = rc.intrinsics
    assert all((f.fx_px, f.fy_px, f.cx_px, f.cy_px) == (intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px) for f in frames)
    assert all(f.depth_scale_m_per_unit == 0.001 for f in frames)
    assert (frames[0].depth_mm > 0).mean() > 0.3  # a real depth image, not an empty one


def test_topic_names_are_configurable(drive, tmp_path):
    path = tmp_path / "renamed"
    summary = write_bag(path, drive, topics=ORIGINAL_STYLE_TOPICS,
                        render_config=_half_size_render_config(drive.config.camera), max_frames=2, duration_s=1.0,
                        return_samples=True)
    assert set(summary.messages) == {"/camera/camera/color/image_raw", "/camera/camera/color/camera_info",
                                     "/camera/camera/aligned_depth_to_color/image_raw", "/husky/odom", "/fix",
                                     "/bno085/imu"}
    got = list(read_bag(path, ORIGINAL_STYLE_TOPICS))
    e, g = _by_type(summary.samples), _by_type(got)
    for kind in e:
        _assert_samples_identical(g[kind], e[kind])
    # One stream only.
    gnss_only = list(read_bag(path, ORIGINAL_STYLE_TOPICS, streams=["gnss"]))
    _assert_samples_identical(gnss_only, e[GnssFix])
    # From a mapping (a TOML table), unknown keys refused.
    assert BagTopics.from_mapping({"gnss": "/fix"}) == BagTopics(gnss="/fix")
    with pytest.raises(DataError, match="unknown key"):
        BagTopics.from_mapping({"gps": "/fix"})
    with pytest.raises(DataError, match="both"):
        BagTopics(rgb="/a", depth="/a")
    with pytest.raises(DataError, match="not a topic name"):
        BagTopics(imu="")
    # The default names do not match this bag: the error lists what the bag has.
    with pytest.raises(DataError) as err:
        read_bag(path)
    msg = str(err.value)
    assert str(path) in msg and "/registered/rgb/image" in msg and "/fix (sensor_msgs/msg/NavSatFix)" in msg
    with pytest.raises(DataError) as err:
        read_bag(path, dataclasses.replace(ORIGINAL_STYLE_TOPICS, imu="/imu/data"), streams=("imu",))
    msg = str(err.value)
    assert "no imu topic '/imu/data'" in msg and "/bno085/imu (sensor_msgs/msg/Imu)" in msg


def test_rgb8_32fc1_and_the_preset_intrinsics_without_camera_info(drive, tmp_path):
    path = tmp_path / "rgb8_32fc1"
    summary = write_bag(path, drive, max_frames=2, duration_s=0.5, rgb_encoding="rgb8", depth_encoding="32FC1",
                        camera_info=False, return_samples=True)  # full 848x480 preset frames
    assert "/registered/rgb/camera_info" not in summary.messages
    with read_bag(path, streams=("rgbd",)) as reader:
        frames = list(reader)
        stats = reader.stats()
    _assert_samples_identical(frames, _by_type(summary.samples)[RgbdFrame])  # 32FC1 m -> mm is exact for uint16
    assert stats["intrinsics_sources"] == {"D435 preset 848x480": 2}
    p = D435_COLOUR_848x480
    assert (frames[0].fx_px, frames[0].fy_px, frames[0].cx_px, frames[0].cy_px) == (p.fx_px, p.fy_px, p.cx_px, p.cy_px)
    # Configured intrinsics win over the preset.
    mine = Intrinsics(848, 480, 600.0, 601.0, 424.0, 240.0, 0.001, "configured")
    with read_bag(path, streams=("rgbd",), intrinsics=mine) as reader:
        f = next(reader)
        assert (f.fx_px, f.cy_px) == (600.0, 240.0) and reader.stats()["intrinsics_sources"] == {"configured": 1}
    # A size with no preset and no CameraInfo: say so.
    small = tmp_path / "small_no_info"
    write_bag(small, drive, render_config=_half_size_render_config(drive.config.camera), max_frames=1,
              duration_s=0.2, camera_info=False)
    with pytest.raises(DataError, match=r"topic /registered/rgb/image, message 0: no CameraInfo .* 424x240"):
        list(read_bag(small, streams=("rgbd",)))


def test_seek_by_receive_time(bag):
    path, summary = bag
    expected = [s for s in summary.samples if 1.0 <= s.receipt_s - ns_to_s(DEFAULT_START_NS + 1_000_000) < 2.0]
    got = list(read_bag(path, start_s=1.0, stop_s=2.0))  # the bag starts with the first odometry message (1 ms)
    e, g = _by_type(expected), _by_type(got)
    for kind in e:
        _assert_samples_identical(g[kind], e[kind])
    assert len(g[GnssFix]) == 10 and len(g[RgbdFrame]) == 0  # the 6 frames are all in the first 0.6 s
    with pytest.raises(DataError, match="start_s must be"):
        read_bag(path, start_s=-1.0)


def test_depth_32fc1_conversion_is_exact_for_every_millimetre_value():
    mm = np.arange(65536, dtype=np.uint16)
    metres = (mm.astype(np.float64) / 1000.0).astype(np.float32)
    assert np.array_equal(depth_m_to_mm(metres), mm)
    assert list(depth_m_to_mm(np.array([np.nan, np.inf, -1.0, 0.0, 70.0, 0.0004, 0.0006], np.float32))) == \
        [0, 0, 0, 0, 0, 0, 1]


def test_imu_yaw_offset(drive, tmp_path):
    path = tmp_path / "imu_offset"
    summary = write_bag(path, drive, max_frames=0, duration_s=1.0, imu_yaw_offset_rad=0.3, return_samples=True)
    ori = list(read_bag(path, streams=("imu",), imu_yaw_offset_rad=0.3))
    _assert_samples_identical(ori, _by_type(summary.samples)[Orientation])
    n = len(ori)
    heading = np.array([o.heading_map_rad for o in ori])
    assert np.max(np.abs(heading - drive.imu.yaw_rad[:n])) < 1e-12
    assert np.max(np.abs(np.array([o.yaw_rad for o in ori]) - (drive.imu.yaw_rad[:n] - 0.3))) < 1e-12
    # No camera topics in this bag: the default streams are the ones present.
    with read_bag(path) as reader:
        assert reader.streams == ("gnss", "imu", "odometry")


# -- the write is atomic -----------------------------------------------------------------------
def test_an_interrupted_write_leaves_no_bag(drive, tmp_path):
    path = tmp_path / "interrupted"

    def boom(frames_done):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_bag(path, drive, render_config=_half_size_render_config(drive.config.camera), max_frames=3,
                  duration_s=1.0, progress=boom)
    assert not path.exists() and os.listdir(tmp_path) == []
    write_bag(path, drive, max_frames=0, duration_s=0.5)
    with pytest.raises(DataError, match="already exists"):
        write_bag(path, drive, max_frames=0, duration_s=0.5)
    write_bag(path, drive, max_frames=0, duration_s=0.2, overwrite=True)
    assert os.listdir(tmp_path) == ["interrupted"]
    assert len(list(read_bag(path, streams=("gnss",)))) == np.count_nonzero(drive.gnss.t_s <= 0.2)


# -- replay as a SensorSource ------------------------------------------------------------------
class FakeTime:
    def __init__(self, t0: float = 100.0) -> None:
        self.t = t0
        self.slept: list[float] = []

    def clock(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += s


def test_replay_source_as_fast_as_possible_and_at_real_time(bag):
    path, summary = bag
    expected = _by_type(summary.samples)[GnssFix]
    fast = BagReplaySource(path, "gnss", speed=None)
    fast.open(lambda: 0.0)
    got = []
    while (s := fast.read(0.0)) is not None:
        got.append(s)
    assert fast.finished and fast.stats()["replayed"] == len(expected)
    fast.close()
    fast.close()  # twice is fine
    _assert_samples_identical(got, expected)

    ft = FakeTime()
    src = BagReplaySource(path, "gnss", speed=2.0, sleep=ft.sleep)
    src.open(ft.clock)
    t_open = ft.t
    with read_bag(path) as reader:
        bag_start = ns_to_s(reader.start_ns)  # the bag's first message, any topic
    assert bag_start < got[0].receipt_s
    delivered = []
    for _ in range(10_000):
        s = src.read(0.1)
        assert not ft.slept or ft.slept[-1] <= 0.1 + 1e-12  # never blocks past the timeout
        if s is None:
            if src.finished:
                break
            continue
        delivered.append((ft.t, s))
    assert [s for _, s in delivered] == got
    for t, s in delivered:  # each at its receive time, half speed-scaled, after the bag's first message
        assert t == pytest.approx(t_open + (s.receipt_s - bag_start) / 2.0, abs=1e-6)

    ft2 = FakeTime(5.0)
    restamped = BagReplaySource(path, "imu", speed=None, restamp=True)
    restamped.open(ft2.clock)
    s = restamped.read(0.1)
    assert isinstance(s, Orientation) and s.receipt_s == 5.0


def test_replay_source_runs_in_a_sensor_thread(bag):
    path, summary = bag
    expected = _by_type(summary.samples)[RgbdFrame]
    thread = SensorThread(BagReplaySource(path, "rgbd", speed=None), queue_size=64)
    done = threading.Event()
    seen = []
    thread.add_listener(lambda s: (seen.append(s), len(seen) == len(expected) and done.set()))
    thread.start()
    try:
        assert done.wait(20.0)
    finally:
        assert thread.stop()
    _assert_samples_identical(seen, expected)
    # A bad bag is a DeviceError at open (the thread reports it and retries).
    with pytest.raises(DeviceError, match="no such directory"):
        BagReplaySource(path.parent / "nope", "rgbd").open(lambda: 0.0)
    with pytest.raises(DataError, match="unknown stream"):
        BagReplaySource(path, "lidar")


# -- hand-made bags for the error cases ----------------------------------------------------------
def _craft(path, topics: dict[str, tuple[str, list]]) -> None:
    """topics: name -> (msgtype, [(log_ns, message), ...])."""
    from rosbags.rosbag2 import Writer

    m = _Msgs()
    with Writer(path, version=8) as w:
        for topic, (msgtype, msgs) in topics.items():
            conn = w.add_connection(topic, msgtype, typestore=m.ts)
            for log_ns, msg in msgs:
                w.write(conn, log_ns, m.ts.serialize_cdr(msg, msgtype))


M = _Msgs()
RGB = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
DEPTH = np.arange(20, dtype=np.uint16).reshape(4, 5) * 100


def _info(stamp, w=5, h=4):
    return M.camera_info(stamp, w, h, 5.0, 5.0, 2.0, 1.5)


def _rgbd_bag(path, rgb_msgs, depth_msgs, info=True):
    topics = {"/registered/rgb/image": (MSG_IMAGE, rgb_msgs), "/registered/depth/image": (MSG_IMAGE, depth_msgs)}
    if info:
        topics["/registered/rgb/camera_info"] = (MSG_CAMERA_INFO, [(1, _info(0))])
    _craft(path, topics)


def test_not_a_bag(tmp_path, bag):
    with pytest.raises(DataError, match="no such directory"):
        read_bag(tmp_path / "missing")
    with pytest.raises(DataError, match="not a ROS 2 bag.*Pass the bag's directory"):
        read_bag(bag[0] / "sim_drive.db3")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no metadata.yaml"):
        read_bag(tmp_path / "empty")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 8}\n")
    with pytest.raises(DataError, match=rf"bag {broken}: cannot be read as a ROS 2 bag"):
        read_bag(broken)
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "metadata.yaml").write_text("{{{ not yaml")
    with pytest.raises(DataError, match="cannot be read as a ROS 2 bag"):
        read_bag(garbage)


def test_wrong_message_type_on_a_topic(tmp_path):
    path = tmp_path / "wrong_type"
    imu = M.Imu(header=M.header(1, "imu"), orientation=M.quaternion_yaw(0.1), orientation_covariance=np.zeros(9),
                angular_velocity=M.Vector3(x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
                linear_acceleration=M.Vector3(x=0.0, y=0.0, z=0.0), linear_acceleration_covariance=np.zeros(9))
    _craft(path, {"/gnss/fix": (MSG_IMU, [(5, imu)])})
    with pytest.raises(DataError) as err:
        read_bag(path, streams=("gnss",))
    msg = str(err.value)
    assert f"bag {path}, topic /gnss/fix: message type sensor_msgs/msg/Imu" in msg
    assert "must carry sensor_msgs/msg/NavSatFix" in msg


def test_frames_with_mismatched_sizes_or_encodings(tmp_path):
    cases = {
        "size": ([(10, M.image(0, RGB, "rgb8"))], [(11, M.image(0, DEPTH[:3], "16UC1"))],
                 r"topic /registered/depth/image, message 0: depth is 5x3 but the colour image .* message 0\) is 5x4"),
        "rgb_encoding": ([(10, M.image(0, RGB[..., 0], "mono8"))], [(11, M.image(0, DEPTH, "16UC1"))],
                         r"topic /registered/rgb/image, message 0: rgb encoding 'mono8' is not supported"),
        "depth_encoding": ([(10, M.image(0, RGB, "bgr8"))], [(11, M.image(0, DEPTH.astype(np.uint8), "8UC1"))],
                           r"topic /registered/depth/image, message 0: depth encoding '8UC1' is not supported"),
        "truncated": ([(10, M.image(0, RGB, "bgr8"))],
                      [(11, dataclasses.replace(M.image(0, DEPTH, "16UC1"), data=np.zeros(30, np.uint8)))],
                      r"topic /registered/depth/image, message 0: 16UC1 image 5x4: step 10 and 30 data bytes"),
    }
    for name, (rgb_msgs, depth_msgs, pattern) in cases.items():
        path = tmp_path / name
        _rgbd_bag(path, rgb_msgs, depth_msgs)
        with pytest.raises(DataError, match=pattern) as err:
            list(read_bag(path))
        assert str(path) in str(err.value), name
    # Bytes that are no Image at all.
    path = tmp_path / "garbled"
    from rosbags.rosbag2 import Writer

    with Writer(path, version=8) as w:
        for topic in ("/registered/rgb/image", "/registered/depth/image"):
            conn = w.add_connection(topic, MSG_IMAGE, typestore=M.ts)
            w.write(conn, 10, M.ts.serialize_cdr(M.image(0, RGB if "rgb" in topic else DEPTH,
                                                         "bgr8" if "rgb" in topic else "16UC1"), MSG_IMAGE))
            w.write(conn, 20, b"\x00\x01\x00\x00\xff")
    with read_bag(path, intrinsics=Intrinsics(5, 4, 5.0, 5.0, 2.0, 1.5)) as reader:
        assert next(reader).frame_number == 0
        with pytest.raises(DataError, match=rf"bag {path}, topic /registered/(rgb|depth)/image, message 1: cannot be "
                                            "decoded as sensor_msgs/msg/Image"):
            next(reader)
    # A CameraInfo for another size.
    path = tmp_path / "info_size"
    _craft(path, {"/registered/rgb/image": (MSG_IMAGE, [(10, M.image(0, RGB, "rgb8"))]),
                  "/registered/depth/image": (MSG_IMAGE, [(11, M.image(0, DEPTH, "16UC1"))]),
                  "/registered/rgb/camera_info": (MSG_CAMERA_INFO, [(10, _info(0, 8, 6))])})
    with pytest.raises(DataError, match=r"message 0: the image is 5x4 but CameraInfo message 0 .* is 8x6"):
        list(read_bag(path))


def test_pairing_on_exact_stamps_and_big_endian_depth(tmp_path):
    path = tmp_path / "pairs"
    big = M.image(2000, DEPTH.astype(">u2"), "16UC1")
    big = dataclasses.replace(big, is_bigendian=1)
    _rgbd_bag(path, [(5, M.image(500, RGB, "bgr8")), (10, M.image(1000, RGB, "bgr8")), (20, M.image(2000, RGB, "bgr8")),
                     (30, M.image(3000, RGB, "bgr8"))],
              [(15, M.image(1000, DEPTH, "16UC1")), (31, M.image(3001, DEPTH, "16UC1")), (25, big)])
    with read_bag(path) as reader:
        frames = list(reader)
        stats = reader.stats()
    assert [f.device_time_s for f in frames] == [1e-6, 2e-6]  # the stamp-3000 rgb has no depth at 3000 exactly
    assert [f.receipt_s for f in frames] == [15e-9, 25e-9] and [f.frame_number for f in frames] == [0, 1]
    assert np.array_equal(frames[0].rgb, RGB[..., ::-1]) and np.array_equal(frames[1].depth_mm, DEPTH)
    assert stats["unpaired_rgb"] == 2 and stats["unpaired_depth"] == 1  # stamp 500 dropped once 1000 paired
    assert (frames[0].fx_px, frames[0].cx_px) == (5.0, 2.0)


def test_navsatfix_without_a_fix_and_imu_without_orientation(tmp_path):
    path = tmp_path / "nofix"
    fix = M.NavSatFix(header=M.header(7, "gnss"), status=M.NavSatStatus(status=-1, service=1), latitude=math.nan,
                      longitude=math.nan, altitude=math.nan, position_covariance=np.zeros(9),
                      position_covariance_type=0)
    rtk = dataclasses.replace(fix, status=M.NavSatStatus(status=2, service=1), latitude=46.28, longitude=-119.68,
                              altitude=150.0)
    imu = M.Imu(header=M.header(9, "imu"), orientation=M.quaternion_yaw(0.0),
                orientation_covariance=np.array([-1.0] + [0.0] * 8),
                angular_velocity=M.Vector3(x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
                linear_acceleration=M.Vector3(x=0.0, y=0.0, z=0.0), linear_acceleration_covariance=np.zeros(9))
    _craft(path, {"/gnss/fix": (MSG_NAVSATFIX, [(10, fix), (20, rtk)]), "/imu/data": (MSG_IMU, [(30, imu)])})
    a, b = list(read_bag(path, streams=("gnss",)))
    assert (a.fix_quality, a.lat_deg, a.lon_deg, a.altitude_m, a.lat_sd_m) == (0, None, None, None, None)
    assert (b.fix_quality, b.lat_deg, b.lon_deg, b.altitude_m, b.lat_sd_m) == (4, 46.28, -119.68, 150.0, None)
    with pytest.raises(DataError, match=r"topic /imu/data, message 0: the Imu message carries no orientation"):
        list(read_bag(path, streams=("imu",)))
    with read_bag(path) as reader:
        assert isinstance(reader, BagReader) and reader.streams == ("gnss", "imu")
        assert reader.missing_streams == ("rgbd", "odometry")


def test_bag_cli_writes_and_describes_a_bag(tmp_path, capsys):
    import argparse

    from conftest import make_block_map as block

    from seetree_appliance.cli import bag_cmd
    from seetree_appliance.orchard.geojson_io import save_map

    parser = argparse.ArgumentParser(prog="seetree")
    bag_cmd.register(parser.add_subparsers())
    map_path = tmp_path / "m.geojson"
    save_map(block(rows=3, trees_per_row=10, tree_spacing_m=1.2, post_every=5), map_path)
    out = tmp_path / "cli_bag"
    args = parser.parse_args(["bag", "write", str(out), "--map", str(map_path), "--duration-s", "0.5", "--frames", "1",
                              "--gnss-topic", "/fix"])
    assert args.func(args) == 0
    assert "1 frames" in capsys.readouterr().out
    args = parser.parse_args(["bag", "info", str(out), "--gnss-topic", "/fix"])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "topic /fix" in text and "rgbd" in text and "gnss" in text and "not in the bag" not in text
    args = parser.parse_args(["bag", "info", str(out)])
    assert args.func(args) == 0
    assert "gnss      not in the bag (topics /gnss/fix)" in capsys.readouterr().out
