"""Export rendered frames in the original's ground-truth layout (REFERENCE.md section 2.5).

    OUT/rgb/NNNNNN.png     BGR colour, 8-bit
    OUT/depth/NNNNNN.png   z in mm, 16-bit (same name as the RGB file)
    OUT/data/NNNNNN.json   ground_truth_width (m), x_position_in_image (px) of the target trunk,
                           plus extra fields the original's reader ignores
    OUT/masks/NNNNNN.png   instance ids, 16-bit (0 = none; ids are listed in the JSON)

Frames are taken along row traversals at a fixed spacing of travel, a stretch of up to
`frames_per_traversal` from each, each traversal in a random alley and direction under the
next lighting preset. Each file is written
under a temporary name and renamed into place, JSON last, so an interrupted export leaves
only complete files and every JSON's images exist.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.render.config import LIGHTING_PRESETS, RenderConfig
from seetree_appliance.sim.render.renderer import (
    CameraPose,
    InstanceTruth,
    RenderedFrame,
    Renderer,
)
from seetree_appliance.sim.render.scene import Scene
from seetree_appliance.sim.sensors import camera_poses
from seetree_appliance.sim.trajectory import row_traversal
from seetree_appliance.sim.world import World

SUBDIRS = ("rgb", "depth", "data", "masks")
TARGET_MAX_DEPTH_M = 2.0        # the target trunk is one the width pipeline would measure (its depth filter)


@dataclass(frozen=True)
class ExportSummary:
    out_dir: Path
    images: int
    traversals: int
    frames_without_target: int  # rendered but skipped: no trunk within TARGET_MAX_DEPTH_M near the centre


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")     # keep the suffix: cv2 picks the format by it
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:       # includes Ctrl-C: never leave a half-written temporary behind
        tmp.unlink(missing_ok=True)
        raise


def _imwrite(image: np.ndarray) -> Callable[[Path], None]:
    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), image):
            raise DataError(f"could not write {tmp} (disk full or read-only?)")
    return write


def _prepare(out_dir: Path) -> None:
    try:
        for sub in SUBDIRS:
            (out_dir / sub).mkdir(parents=True, exist_ok=True)
            for stale in (out_dir / sub).glob(".*.tmp.*"):     # left by a killed export
                stale.unlink()
        probe = out_dir / "data" / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise DataError(f"--out {out_dir}: cannot write there ({exc.strerror}); choose a writable directory") \
            from None


def pick_target(frame: RenderedFrame, width_px: int) -> InstanceTruth | None:
    """The trunk or post the image is 'of': the one nearest the image centre among those close
    enough to measure (as each GT image of the original holds one measured trunk)."""
    near = [i for i in frame.instances
            if i.depth_m < TARGET_MAX_DEPTH_M and 0 <= i.x_position_px <= width_px - 1 and i.pixel_count > 0]
    if not near:
        return None
    return min(near, key=lambda i: abs(i.x_position_px - (width_px - 1) / 2))


def continuous_x_px(x_optical_px: float) -> float:
    """The width pipeline reports x in the continuous convention (column u covers [u, u + 1));
    the JSON follows it so that its x compares directly with the pipeline's."""
    return x_optical_px + 0.5


def _instance_record(i: InstanceTruth) -> dict:
    return {"instance_id": i.instance_id, "object_index": i.object_index, "class": i.class_name,
            "class_id": i.class_id, "width_m": round(i.width_m, 5),
            "x_position_px": round(continuous_x_px(i.x_position_px), 2),
            "depth_m": round(i.depth_m, 4), "pixel_count": i.pixel_count}


def frame_record(frame: RenderedFrame, target: InstanceTruth, config: RenderConfig, orchard_map: OrchardMap) -> dict:
    intr = config.intrinsics
    return {
        # The original's two fields (TrunkAnalyzerAnalyzer reads only these).
        "ground_truth_width": round(target.width_m, 5),
        "x_position_in_image": int(np.floor(continuous_x_px(target.x_position_px))),   # the column it lies in
        # Extras.
        "class": target.class_name,
        "depth_m": round(target.depth_m, 4),
        "object_index": target.object_index,
        "object_id": orchard_map.objects[target.object_index].id,
        "instance_id": target.instance_id,
        "x_position_in_image_px": round(continuous_x_px(target.x_position_px), 2),
        "reference_row_px": frame.reference_row_px,
        "instances": [_instance_record(i) for i in frame.instances],
        "camera_pose": {"x_m": round(frame.pose.x_m, 4), "y_m": round(frame.pose.y_m, 4),
                        "yaw_rad": round(frame.pose.yaw_rad, 5),
                        "height_m": config.camera_height_m if frame.pose.height_m is None else frame.pose.height_m},
        "intrinsics": {"width_px": intr.width_px, "height_px": intr.height_px, "fx_px": intr.fx_px,
                       "fy_px": intr.fy_px, "cx_px": intr.cx_px, "cy_px": intr.cy_px, "depth_unit_m": 0.001},
        "lighting": config.lighting.name,
    }


def export_dataset(out_dir: str | os.PathLike, n_images: int, seed: int, orchard_map: OrchardMap,
                   config: RenderConfig | None = None, sim_config: SimConfig | None = None,
                   lighting: str = "mixed", spacing_m: float = 0.4, frames_per_traversal: int = 25,
                   progress: Callable[[int], None] | None = None) -> ExportSummary:
    """Render `n_images` frames along row traversals of `orchard_map`'s simulated world.

    lighting: a preset name, or 'mixed' to cycle sun / shade / overcast per traversal.
    progress: called with 1 after each image written (e.g. a tqdm bar's update)."""
    if n_images < 1:
        raise DataError(f"--images must be >= 1 (got {n_images})")
    if frames_per_traversal < 1:
        raise DataError(f"frames per traversal must be >= 1 (got {frames_per_traversal})")
    if spacing_m <= 0:
        raise DataError(f"--spacing-m must be > 0 (got {spacing_m})")
    if lighting != "mixed" and lighting not in LIGHTING_PRESETS:
        raise DataError(f"unknown lighting {lighting!r}; use mixed or one of {', '.join(LIGHTING_PRESETS)}")
    out = Path(out_dir)
    _prepare(out)
    config = config or RenderConfig()
    sim_config = sim_config or SimConfig.default()
    r_world, r_scene, r_traj = np.random.default_rng(seed).spawn(3)
    world = World.from_map(orchard_map, sim_config, r_world)
    scene = Scene.from_world(world, r_scene)
    names = list(LIGHTING_PRESETS) if lighting == "mixed" else [lighting]
    renderers = [Renderer(scene, replace(config, lighting=LIGHTING_PRESETS[n])) for n in names]
    alleys = list(world.interior_alleys) or list(range(world.n_alleys))
    written = skipped = traversal = 0
    while written < n_images:
        if traversal >= 4 * len(alleys) and written == 0:
            raise DataError("no frame shows a trunk within 2 m near the image centre; check the map")
        alley = alleys[int(r_traj.integers(len(alleys)))]
        direction = 1 if r_traj.random() < 0.5 else -1
        traj = row_traversal(world, alley, direction, r_traj)
        renderer = renderers[traversal % len(renderers)]
        traversal += 1
        # A stretch of at most `frames_per_traversal` frames from a random start: many alleys,
        # directions and lights in a data set, rather than one long row.
        span_m = min(frames_per_traversal * spacing_m, traj.length_m)
        start_m = r_traj.uniform(0.0, traj.length_m - span_m + 1e-9)
        distances = np.arange(start_m, start_m + span_m, spacing_m)
        times = np.interp(distances, traj.cumulative_distance_m, traj.t_s)
        poses = camera_poses(traj, times, sim_config.camera)
        for k in range(times.size):
            if written >= n_images:
                break
            pose = CameraPose(float(poses["cam_x_m"][k]), float(poses["cam_y_m"][k]),
                              float(poses["cam_yaw_rad"][k]))
            frame = renderer.render(pose, frame_seed=seed * 1_000_003 + written)
            target = pick_target(frame, config.intrinsics.width_px)
            if target is None:
                skipped += 1
                continue
            _write_frame(out, f"{written:06d}", frame, frame_record(frame, target, renderer.config, orchard_map))
            written += 1
            if progress:
                progress(1)
    return ExportSummary(out, written, traversal, skipped)


def _write_frame(out: Path, name: str, frame: RenderedFrame, record: dict) -> None:
    if frame.instance_id.max(initial=0) > np.iinfo(np.uint16).max:
        raise DataError(f"frame {name}: more than 65535 instances cannot be stored in a 16-bit mask")
    _write_atomic(out / "rgb" / f"{name}.png", _imwrite(frame.bgr))
    _write_atomic(out / "depth" / f"{name}.png", _imwrite(frame.depth_mm))
    _write_atomic(out / "masks" / f"{name}.png", _imwrite(frame.instance_id.astype(np.uint16)))
    text = json.dumps(record, indent=1)
    _write_atomic(out / "data" / f"{name}.json", lambda tmp: tmp.write_text(text))
