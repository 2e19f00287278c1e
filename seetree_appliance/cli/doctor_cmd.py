"""`seetree doctor [--sim]`: which sensors answer, at what rate, with what errors, and what to check."""

from __future__ import annotations

from seetree_appliance.fileio import write_json_file

DEFAULT_MAP = "maps/demo_orchard.geojson"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "doctor", help="list the sensors found, with their rates and errors over a few seconds",
        description="Opens the camera, GNSS, IMU and wheel input with the real drivers for --seconds and reports "
                    "each one's rate, errors and drops. For a device that delivers nothing it says what to check. "
                    "With --sim the drivers read the simulated devices of one simulated drive.")
    p.add_argument("--sim", action="store_true", help="the simulated devices (no hardware needed)")
    p.add_argument("--seconds", type=float, default=5.0, help="how long to read each device (default %(default)s)")
    p.add_argument("--map", default=DEFAULT_MAP, help=f"orchard map for --sim (default {DEFAULT_MAP})")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated drive (--sim)")
    p.add_argument("--gnss-port", help="GNSS serial port (default /dev/seetree-gnss, else the first /dev/ttyACM*)")
    p.add_argument("--imu-port", default="/dev/seetree-imu", help="BNO085 UART port (default %(default)s)")
    p.add_argument("--imu-interface", default="uart", choices=("uart", "i2c"))
    p.add_argument("--imu-i2c-bus", type=int, default=7, help="I2C bus of the BNO085 (default %(default)s)")
    p.add_argument("--wheel-url", default="udp://0.0.0.0:5606", help="wheel odometry input (default %(default)s)")
    p.add_argument("--camera-preset", default="848x480@15", help="camera preset (default %(default)s)")
    p.add_argument("--json", help="also write the report as JSON here")
    p.set_defaults(func=_doctor)


def _doctor(args) -> int:
    from tqdm import tqdm

    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.sensors.doctor import (
        default_sources,
        format_reports,
        run_doctor,
    )

    if not 0.5 <= args.seconds <= 600:
        raise SeeTreeError(f"--seconds must be within 0.5..600 (got {args.seconds})")
    rig = None
    if args.sim:
        from seetree_appliance.orchard.geojson_io import load_map
        from seetree_appliance.sim.rig import SimulatedRig

        rig = SimulatedRig.from_map(load_map(args.map), seed=args.seed, camera_preset=args.camera_preset).start()
        sources = rig.driver_sources()
    else:
        sources = default_sources(args.gnss_port, args.imu_port, args.imu_interface, args.imu_i2c_bus,
                                  args.wheel_url, args.camera_preset)
    try:
        with tqdm(total=round(args.seconds, 1), desc="reading sensors", unit="s", leave=False,
                  bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s") as bar:
            def progress(elapsed: float) -> None:
                bar.n = round(elapsed, 1)
                bar.refresh()

            reports = run_doctor(sources, args.seconds, progress=progress)
    finally:
        if rig is not None:
            rig.stop()
    print(("simulated devices (--sim): " if args.sim else "") + f"{args.seconds:.0f} s per device\n")
    print(format_reports(reports))
    if args.json:
        write_json_file(args.json, [r.as_dict() for r in reports], what="the doctor's report")
        print(f"\nwrote {args.json}")
    return 0 if all(r.ok for r in reports) else 1
