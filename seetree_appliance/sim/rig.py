"""Every simulated device of one simulated drive, behind the real drivers' interfaces.

    rig = SimulatedRig.from_map(orchard_map, seed=0).start()
    sources = rig.driver_sources()      # the REAL drivers, pointed at the simulated devices
    ...
    rig.stop()

- camera: `sim.realsense_device.SimulatedD435`, a pyrealsense2 software_device fed by the
  renderer, opened by `sensors.realsense.RealSenseSource` through `pipeline.set_device`;
- GNSS: `sim.gnss_device.SimulatedZedF9P`, NMEA on a pseudo-terminal, read by
  `sensors.gnss_nmea.GnssNmeaSource`;
- IMU: `sim.bno085_device.Bno085Emulator`, SHTP over a pseudo-terminal, read by
  `sensors.bno08x.Bno08xSource` (the adafruit_bno08x library);
- wheel: `sim.wheel_device.WheelUdpSender`, $SEEWO lines over UDP on loopback, read by
  `sensors.wheel.WheelSource`.

All four follow the same drive (one `SimRun` of a row traversal), paced in real time from
`start()` (from drive time `start_s`, 0 by default), so the samples the drivers deliver can
be checked against the simulation.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sim.config import SimConfig

DEVICES = ("camera", "gnss", "imu", "wheel")


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port nobody holds now (the driver binds it next; loopback only)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class SimulatedRig:
    world: Any
    run: Any  # sim.run.SimRun: the drive every device follows
    camera: Any = None
    gnss: Any = None
    imu: Any = None
    wheel: Any = None
    wheel_port: int = 0
    devices: tuple[str, ...] = DEVICES
    start_s: float = 0.0  # the drive time the devices started at
    started_s: float | None = None  # time.monotonic() at which the devices were at drive time start_s

    @classmethod
    def from_map(cls, orchard_map: OrchardMap, seed: int = 0, *, alley: int | None = None, direction: int = 1,
                 sim_config: SimConfig | None = None, camera_preset: str = "848x480@15",
                 devices: tuple[str, ...] = DEVICES, drive: str = "traversal",
                 row_lead_m: float = 40.0, next_row_m: float = 25.0, serpentine_rows: int = 5,
                 start_s: float = 0.0) -> "SimulatedRig":
        """`drive`: "traversal" (one alley end to end), "demo" (the last `row_lead_m` of an
        alley, a headland turn, and `next_row_m` into the next alley: demo.demo_drive) or
        "serpentine" (`serpentine_rows` whole alleys with the turns between: trajectory.serpentine_drive).
        `start_s`: every device starts at this drive time (ValueError past the drive's end)."""
        from seetree_appliance.sim.render.scene import Scene
        from seetree_appliance.sim.run import simulate_run
        from seetree_appliance.sim.trajectory import row_traversal
        from seetree_appliance.sim.world import World

        unknown = set(devices) - set(DEVICES)
        if unknown:
            raise ValueError(f"unknown simulated devices {sorted(unknown)}; choose from {', '.join(DEVICES)}")
        sim_config = sim_config or SimConfig.default()
        r_world, r_scene, r_traj, r_run = np.random.default_rng([seed, 23]).spawn(4)
        world = World.from_map(orchard_map, sim_config, r_world)
        if drive == "demo":
            from seetree_appliance.sim.trajectory import demo_drive

            traj = demo_drive(world, r_traj, row_lead_m, next_row_m)
        elif drive == "traversal":
            if alley is None:
                alleys = world.interior_alleys or tuple(range(world.n_alleys))
                alley = alleys[len(alleys) // 2]
            traj = row_traversal(world, alley, direction, r_traj)
        elif drive == "serpentine":
            from seetree_appliance.sim.trajectory import serpentine_drive

            traj = serpentine_drive(world, r_traj, serpentine_rows)
        else:
            raise ValueError(f"unknown drive {drive!r}; use traversal, demo or serpentine")
        run = simulate_run(world, traj, sim_config, r_run)
        if not 0.0 <= start_s < run.truth.duration_s - 1.0:
            raise ValueError(f"start_s {start_s:g} s is outside the {run.truth.duration_s:.0f} s drive")
        rig = cls(world, run, devices=tuple(devices), start_s=float(start_s))
        if "camera" in devices:
            from seetree_appliance.sim.realsense_device import SimulatedD435

            rig.camera = SimulatedD435(Scene.from_world(world, r_scene), traj, preset=camera_preset,
                                       camera=sim_config.camera, seed=seed, start_s=start_s)
        if "gnss" in devices:
            from seetree_appliance.sim.gnss_device import SimulatedZedF9P

            rig.gnss = SimulatedZedF9P(run, start_s=start_s)
        if "imu" in devices:
            from seetree_appliance.sim.bno085_device import Bno085Emulator

            rig.imu = Bno085Emulator(run.imu, t0_s=start_s)
        if "wheel" in devices:
            from seetree_appliance.sim.wheel_device import WheelUdpSender

            rig.wheel_port = free_udp_port()
            rig.wheel = WheelUdpSender(run.wheel, ("127.0.0.1", rig.wheel_port), start_s=start_s)
        return rig

    def start(self) -> "SimulatedRig":
        """Starts every device, the camera first: it renders a frame to warm up before its clock
        starts (seconds on a cold numba cache), and the others start on its heels. `started_s` is
        the camera's clock zero (without a camera, the moment the first device started), so that
        drive time = start_s + (monotonic - started_s) for every device within milliseconds."""
        first_start_s = time.monotonic()
        for name in sorted(self.devices, key=lambda n: n != "camera"):
            getattr(self, name).start()
        self.started_s = self.camera.clock_zero_s if "camera" in self.devices else first_start_s
        return self

    def stop(self) -> None:
        """Stops every device; runs every stop even if one fails, then raises the first error."""
        first: BaseException | None = None
        for name in self.devices:
            try:
                getattr(self, name).stop()
            except Exception as exc:  # stop all the others before reporting it
                first = first or exc
        if first is not None:
            raise first

    def __enter__(self) -> "SimulatedRig":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def driver_sources(self) -> dict[str, Any]:
        """The real drivers, each pointed at its simulated device."""
        out: dict[str, Any] = {}
        if self.camera is not None:
            from seetree_appliance.sensors.realsense import RealSenseSource

            out["camera"] = RealSenseSource(self.camera.preset, device_factory=self.camera.device)
        if self.gnss is not None:
            from seetree_appliance.sensors.gnss_nmea import GnssNmeaSource

            out["gnss"] = GnssNmeaSource(self.gnss.path)
        if self.imu is not None:
            from seetree_appliance.sensors.bno08x import Bno08xSource

            out["imu"] = Bno08xSource(interface="uart", port=self.imu.path)
        if self.wheel is not None:
            from seetree_appliance.sensors.wheel import WheelSource

            out["wheel"] = WheelSource(f"udp://127.0.0.1:{self.wheel_port}")
        return out
