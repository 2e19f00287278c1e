"""`seetree bag`: ROS 2 bags (docs/rosbag-replay.md) -- what a bag holds as the drivers' samples,
and a bag written from a simulated drive (argument parsing and printing only).

    seetree bag info BAG [--gnss-topic /fix ...]
    seetree bag write OUT [--map MAP] [--alley 1] [--duration-s 10] [--frames 20]
"""

from __future__ import annotations

TOPIC_FLAGS = (("rgb", "--rgb-topic"), ("depth", "--depth-topic"), ("camera_info", "--camera-info-topic"),
               ("odometry", "--odometry-topic"), ("gnss", "--gnss-topic"), ("imu", "--imu-topic"))
DEFAULT_MAP = "maps/demo_orchard.geojson"


def _topics(args):
    from seetree_appliance.sensors.rosbag_replay import BagTopics
    values = {key: getattr(args, key + "_topic") for key, _ in TOPIC_FLAGS if getattr(args, key + "_topic")}
    return BagTopics.from_mapping(values)


def _info(args) -> int:
    from seetree_appliance.sensors.rosbag_replay import SAMPLE_TYPES, read_bag

    first: dict[str, float] = {}
    last: dict[str, float] = {}
    with read_bag(args.bag, _topics(args), imu_yaw_offset_rad=args.imu_yaw_offset_rad) as reader:
        print(f"bag {args.bag}")
        for topic, msgtype in sorted(reader.bag_topics.items()):
            print(f"  topic {topic:<45} {msgtype}")
        names = {cls: stream for stream, cls in SAMPLE_TYPES.items()}
        for sample in reader:
            stream = names[type(sample)]
            first.setdefault(stream, sample.receipt_s)
            last[stream] = sample.receipt_s
        stats = reader.stats()
    for stream in reader.streams:
        n = stats["samples"][stream]
        span = last.get(stream, 0.0) - first.get(stream, 0.0)
        rate = f"{(n - 1) / span:.1f} Hz" if n > 1 and span > 0 else "-"
        print(f"  {stream:<9} {n:6d} samples over {span:8.2f} s ({rate})")
    topics = _topics(args)
    for stream in reader.missing_streams:
        print(f"  {stream:<9} not in the bag (topics {', '.join(topics.for_stream(stream).values())})")
    if "rgbd" in reader.streams:
        sources = ", ".join(f"{k} ({v} frames)" for k, v in stats["intrinsics_sources"].items()) or "-"
        print(f"  intrinsics: {sources}; unpaired images: {stats['unpaired_rgb']} colour, "
              f"{stats['unpaired_depth']} depth")
    return 0


def _write(args) -> int:
    from pathlib import Path

    import numpy as np

    from seetree_appliance.errors import DataError
    from seetree_appliance.orchard.importers import load_any
    from seetree_appliance.sim.config import SimConfig, load_sim_config
    from seetree_appliance.sim.render.config import RenderConfig
    from seetree_appliance.sim.rosbag_writer import write_bag
    from seetree_appliance.sim.run import simulate_run
    from seetree_appliance.sim.trajectory import row_traversal
    from seetree_appliance.sim.world import World

    if not Path(args.map).is_file():
        raise DataError(f"--map {args.map}: no such file")
    if args.duration_s is not None and not args.duration_s > 0:
        raise DataError(f"--duration-s must be > 0 (got {args.duration_s})")
    cfg = load_sim_config(args.sim_config) if args.sim_config else SimConfig.default()
    r_world, r_traj, r_sim = np.random.default_rng(args.seed).spawn(3)
    world = World.from_map(load_any(args.map), cfg, r_world)
    if not 0 <= args.alley < world.n_alleys:
        raise DataError(f"--alley {args.alley}: the map's block has alleys 0..{world.n_alleys - 1}")
    sim = simulate_run(world, row_traversal(world, args.alley, args.direction, r_traj), cfg, r_sim)
    render = RenderConfig.from_presets(args.preset, args.lighting, cfg.camera)
    summary = write_bag(args.out, sim, topics=_topics(args), render_config=render, scene_seed=args.seed,
                        frame_seed=args.seed, max_frames=args.frames, duration_s=args.duration_s,
                        rgb_encoding=args.rgb_encoding, depth_encoding=args.depth_encoding,
                        camera_info=not args.no_camera_info, overwrite=args.overwrite)
    span = (summary.end_ns - summary.start_ns) / 1e9
    print(f"wrote {summary.path}: {summary.frames} frames, {sum(summary.messages.values())} messages over "
          f"{span:.2f} s")
    for topic, n in sorted(summary.messages.items()):
        print(f"  {topic:<45} {n:6d}")
    return 0


def _add_topic_args(p) -> None:
    from seetree_appliance.sensors.rosbag_replay import BagTopics
    defaults = BagTopics()
    for key, flag in TOPIC_FLAGS:
        p.add_argument(flag, dest=key + "_topic", metavar="TOPIC", help=f"default {getattr(defaults, key)}")


def register(subparsers) -> None:
    bag = subparsers.add_parser("bag", help="ROS 2 bags: replay info, write one from the simulator")
    sub = bag.add_subparsers(dest="bag_command", metavar="SUBCOMMAND", required=True)
    p = sub.add_parser("info", help="the topics of a bag and the samples it replays as")
    p.add_argument("bag", help="bag directory (metadata.yaml + .db3)")
    p.add_argument("--imu-yaw-offset-rad", type=float, default=0.0, help="map heading = IMU yaw + this")
    _add_topic_args(p)
    p.set_defaults(func=_info)
    p = sub.add_parser("write", help="write a simulated row traversal as a bag")
    p.add_argument("out", help="bag directory to create")
    p.add_argument("--map", default=DEFAULT_MAP, help=f"orchard map (default {DEFAULT_MAP})")
    p.add_argument("--sim-config", metavar="TOML", help="simulator overrides")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--alley", type=int, default=1, help="alley to drive (default 1)")
    p.add_argument("--direction", type=int, choices=(1, -1), default=1)
    p.add_argument("--duration-s", type=float, default=10.0, help="seconds of the drive (default 10)")
    p.add_argument("--frames", type=int, default=None, help="at most this many camera frames")
    p.add_argument("--preset", default="848x480", help="D435 colour intrinsics: 848x480 (default) or 640x480")
    p.add_argument("--lighting", default="sun", help="sun, shade, overcast")
    p.add_argument("--rgb-encoding", choices=("bgr8", "rgb8"), default="bgr8")
    p.add_argument("--depth-encoding", choices=("16UC1", "32FC1"), default="16UC1")
    p.add_argument("--no-camera-info", action="store_true", help="write no CameraInfo topic")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag at OUT")
    _add_topic_args(p)
    p.set_defaults(func=_write)
