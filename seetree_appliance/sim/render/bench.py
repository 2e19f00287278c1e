"""Render benchmark: median ms per frame along a simulated row traversal of a map."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.render.config import RenderConfig
from seetree_appliance.sim.render.renderer import CameraPose, Renderer
from seetree_appliance.sim.render.scene import Scene
from seetree_appliance.sim.sensors import camera_poses
from seetree_appliance.sim.trajectory import row_traversal
from seetree_appliance.sim.world import World


@dataclass(frozen=True)
class BenchResult:
    frames: int
    median_ms: float
    p90_ms: float
    median_cpu_ms: float        # process CPU time: less disturbed by other jobs on the machine
    width_px: int
    height_px: int


def bench_render(orchard_map: OrchardMap, config: RenderConfig, frames: int = 100, seed: int = 0,
                 spacing_m: float = 0.1) -> BenchResult:
    """Time `frames` renders (after one warm-up that also compiles or loads the kernel)."""
    sim = SimConfig.default()
    r_world, r_scene, r_traj = np.random.default_rng(seed).spawn(3)
    world = World.from_map(orchard_map, sim, r_world)
    renderer = Renderer(Scene.from_world(world, r_scene), config)
    alleys = world.interior_alleys or tuple(range(world.n_alleys))
    traj = row_traversal(world, alleys[len(alleys) // 2], 1, r_traj)
    distances = 2.0 + spacing_m * np.arange(frames)
    poses = camera_poses(traj, np.interp(distances % traj.length_m, traj.cumulative_distance_m, traj.t_s),
                         sim.camera)
    pose_list = [CameraPose(float(x), float(y), float(a))
                 for x, y, a in zip(poses["cam_x_m"], poses["cam_y_m"], poses["cam_yaw_rad"])]
    renderer.render(pose_list[0])
    wall, cpu = [], []
    for i, pose in enumerate(pose_list):
        t0, c0 = time.perf_counter(), time.process_time()
        renderer.render(pose, frame_seed=i)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    intr = config.intrinsics
    return BenchResult(frames, 1e3 * float(np.median(wall)), 1e3 * float(np.percentile(wall, 90)),
                       1e3 * float(np.median(cpu)), intr.width_px, intr.height_px)
