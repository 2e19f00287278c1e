"""Trunk observations from rendered RGB-D frames, through the real segmenter and width pipeline.

`seetree eval --observations rendered` swaps each simulated drive's observation-level
detections (the noise model in sim/camera.py) for what the perception stack reports. Each
camera frame of the drive is rendered at its true camera pose by the D435-like renderer
(sim/render/), segmented by the ONNX model (perception/segmenter.py) and measured by the
width pipeline (perception/width/). The kept trunks' camera-frame positions go to the
vehicle frame through the same camera mount the simulator used. Odometry, IMU and GNSS stay
the simulator's.

`--observations rendered-masks` runs the same path with the renderer's own instance masks
in place of the model: it separates the model's errors from the pipeline's.

With `visual_odometry` set, the same rendered frames also go through the real visual
odometry (odometry/visual.py, ORB by default), and its forward steps replace the simulator's
VO model in the `visual` odometry source (bridged by `visual_increments` where VO failed).

Rendering and perception cost about 50-80 ms a frame on one core, and a full-row traversal
has ~2,500 frames, so the frames are shared out over worker processes in blocks, and each
drive's result can be cached on disk (`cache_dir`): the file name is a digest of everything
that decides the result (map, simulator config, seed, drive, model bytes, mode).
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.fileio import file_sha256
from seetree_appliance.evaluation.rundata import RunData
from seetree_appliance.sim.config import CameraConfig, SimConfig
from seetree_appliance.sim.run import SimRun
from seetree_appliance.sim.sensors import camera_poses

OBSERVATION_MODES = ("simulated", "rendered", "rendered-masks")
LIGHTING_CYCLE = ("sun", "shade", "overcast")  # drive i is lit by LIGHTING_CYCLE[i % 3]
BLOCK_FRAMES = 100  # frames per work unit: small enough for a smooth progress bar
CACHE_VERSION = 2


@dataclass(frozen=True)
class PerceptionSettings:
    mode: str = "rendered"  # "rendered" (the ONNX model) or "rendered-masks" (the renderer's masks)
    model_path: str = "models/trunks.onnx"
    providers: tuple[str, ...] = ("cpu",)
    preset: str = "848x480"
    camera_height_m: float = 0.6
    visual_odometry: str | None = None  # None (the simulator's VO model), "orb" or "sift"

    def __post_init__(self) -> None:
        if self.mode not in OBSERVATION_MODES[1:]:
            raise DataError(f"observations: unknown mode {self.mode!r}; choose one of {', '.join(OBSERVATION_MODES)}")
        if self.visual_odometry not in (None, "orb", "sift"):
            raise DataError(f"visual odometry: unknown detector {self.visual_odometry!r}; choose orb or sift")


@dataclass(frozen=True)
class FrameObservations:
    """One frame's kept trunks, vehicle frame (x forward, y left), as RunData stores them."""

    xy_m: np.ndarray  # (n, 2)
    width_m: np.ndarray  # (n,)
    is_post: np.ndarray  # (n,) bool


@dataclass(frozen=True)
class PerceptionStats:
    frames: int
    detections: int  # kept by the width pipeline, all frames
    ms_render_median: float
    ms_perception_median: float  # segmenter + width pipeline
    vo_failed_frac: float | None = None  # frames where real VO gave no step (None: VO not run)

    def as_dict(self) -> dict:
        return asdict(self)


def camera_to_vehicle(x_right_m: np.ndarray, z_m: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Camera-frame trunk positions (x right, z along the optical axis) -> vehicle frame."""
    from seetree_appliance.perception.width.geometry import camera_to_vehicle as transform

    return transform(x_right_m, z_m, cam.mount_x_m, cam.mount_y_m, math.radians(cam.mount_yaw_deg))


def truth_detections(frame) -> list:
    """The renderer's instance masks as detections (score 1): the `rendered-masks` mode."""
    from seetree_appliance.perception.detection import make_detection

    found = []
    for inst in frame.instances:
        mask = frame.instance_id == inst.instance_id
        cols = np.flatnonzero(mask.any(axis=0))
        rows = np.flatnonzero(mask.any(axis=1))
        if cols.size == 0:
            continue
        box = np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], float)
        name = "post" if inst.class_id == 1 else "trunk"
        found.append(make_detection(name, inst.class_id + 1, 1.0, box, mask))
    return found


class FramePerceiver:
    """Renderer + segmenter + width pipeline for the frames of the drives of one world."""

    def __init__(self, scene, sim_config: SimConfig, settings: PerceptionSettings) -> None:
        import time

        from seetree_appliance.perception.width import WidthPipeline, WidthPipelineParams
        from seetree_appliance.sim.render import RenderConfig
        from seetree_appliance.sim.render.renderer import Renderer

        self._clock = time.perf_counter
        self.settings = settings
        self.camera = sim_config.camera
        self.renderers = {
            name: Renderer(scene, RenderConfig.from_presets(settings.preset, name, sim_config.camera,
                                                            camera_height_m=settings.camera_height_m))
            for name in LIGHTING_CYCLE}
        segmenter = None
        if settings.mode == "rendered":
            from seetree_appliance.perception import Segmenter, SegmenterConfig

            # One thread per worker: the workers already fill the cores.
            segmenter = Segmenter(settings.model_path, SegmenterConfig(providers=settings.providers,
                                                                        intra_op_threads=1))
        self.segmenter = segmenter
        self.pipeline = WidthPipeline(WidthPipelineParams(), segmenter=segmenter)
        self.intrinsics = next(iter(self.renderers.values())).config.intrinsics

    def render(self, pose, lighting: str, frame_seed: int):
        from seetree_appliance.sim.render.renderer import CameraPose

        return self.renderers[lighting].render(CameraPose(*pose), frame_seed=frame_seed)

    def visual_odometry(self):
        """A fresh VO tracker for the configured detector, its forward axis from the camera mount."""
        from seetree_appliance.odometry.visual import VisualOdometry
        from seetree_appliance.odometry.visual_params import VisualOdometryParams
        from seetree_appliance.odometry.vo_rendered import forward_axis_for_mount

        axis = forward_axis_for_mount(self.camera)
        return VisualOdometry(self.intrinsics, VisualOdometryParams(detector=self.settings.visual_odometry,
                                                                    forward_axis_in_camera=axis))

    def frame(self, pose, lighting: str, frame_seed: int, vo=None) -> tuple[FrameObservations, float, float, float]:
        """(observations, render ms, perception ms, VO forward step or NaN) of one camera pose."""
        t0 = self._clock()
        rendered = self.render(pose, lighting, frame_seed)
        rgb = rendered.bgr[..., ::-1]
        t1 = self._clock()
        detections = truth_detections(rendered) if self.segmenter is None else None
        result = self.pipeline.run(rgb, rendered.depth_mm, detections=detections, source="rendered frame")
        t2 = self._clock()
        trunks = result.trunks
        xy = camera_to_vehicle([t.position_m[0] for t in trunks], [t.position_m[1] for t in trunks], self.camera)
        obs = FrameObservations(xy, np.array([t.width_m for t in trunks], float),
                                np.array([t.class_code == 1 for t in trunks], bool))
        step = vo.step(rgb, rendered.depth_mm).along_track_m if vo is not None else float("nan")
        return obs, (t1 - t0) * 1e3, (t2 - t1) * 1e3, step


# Worker state, inherited through fork (as evaluation.protocol does).
_SHARED: dict = {}


def _frame_seed(seed: int, run_index: int, k: int) -> int:
    return (seed * 1_000_003 + run_index * 100_003 + k) & 0x7FFFFFFF


def _block(job: tuple[int, int, int]) -> tuple[int, int, list, list, list, list]:
    run_index, k0, k1 = job
    perceiver = _SHARED.get("perceiver")
    if perceiver is None:
        perceiver = _SHARED["perceiver"] = FramePerceiver(_SHARED["scene"], _SHARED["sim_config"],
                                                          _SHARED["settings"])
    poses = _SHARED["poses"][run_index]
    lighting = LIGHTING_CYCLE[run_index % len(LIGHTING_CYCLE)]
    seed = _SHARED["seed"]
    vo = None
    if perceiver.settings.visual_odometry:
        vo = perceiver.visual_odometry()
        if k0 > 0:  # the block's first step needs the frame before it (rendered again, identically)
            before = perceiver.render(poses[k0 - 1], lighting, _frame_seed(seed, run_index, k0 - 1))
            vo.step(before.bgr[..., ::-1], before.depth_mm)
    out, ms_r, ms_p, steps = [], [], [], []
    for k in range(k0, k1):
        obs, r, p, step = perceiver.frame(poses[k], lighting, _frame_seed(seed, run_index, k), vo)
        out.append(obs)
        ms_r.append(r)
        ms_p.append(p)
        steps.append(step)
    return run_index, k0, out, ms_r, ms_p, steps


def _run_poses(sim: SimRun, cam: CameraConfig) -> np.ndarray:
    p = camera_poses(sim.truth, np.asarray(sim.frames.t_s, float), cam)
    return np.column_stack([p["cam_x_m"], p["cam_y_m"], p["cam_yaw_rad"]])


def cache_key(map_digest: str, sim_config: SimConfig, seed: int, run: RunData, settings: PerceptionSettings,
              model_digest: str | None) -> str:
    """Digest of everything that decides one drive's rendered observations."""
    from seetree_appliance.sim.config import config_toml_text

    payload = json.dumps({"v": CACHE_VERSION, "map": map_digest, "sim": config_toml_text(sim_config), "seed": seed,
                          "run": run.name, "frames": len(run), "t0": float(run.frame_t_s[0]),
                          "mode": settings.mode, "model": model_digest, "preset": settings.preset,
                          "height": settings.camera_height_m, "vo": settings.visual_odometry}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def _pack(frames: list[FrameObservations]) -> dict[str, np.ndarray]:
    counts = np.array([len(f.width_m) for f in frames], np.int64)
    offsets = np.zeros(len(frames) + 1, np.int64)
    offsets[1:] = np.cumsum(counts)
    cat = lambda attr, shape: (np.concatenate([getattr(f, attr) for f in frames]) if len(frames)
                               else np.zeros(shape))
    return {"obs_start": offsets, "obs_xy_m": cat("xy_m", (0, 2)).reshape(-1, 2),
            "obs_width_m": cat("width_m", (0,)), "obs_is_post": cat("is_post", (0,)).astype(bool)}


def _load_cached(path: Path, run: RunData) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in ("obs_start", "obs_xy_m", "obs_width_m", "obs_is_post", "vo_forward_m")}
            ms = z["ms"]
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # missing, truncated or foreign: render again (and overwrite)
    if len(data["obs_start"]) != len(run) + 1 or len(data["vo_forward_m"]) != len(run):
        return None
    data["ms"] = ms
    return data


def _save_cached(path: Path, data: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    try:
        np.savez(tmp, **data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise DataError(f"rendered-observation cache {path.parent}: could not write {path.name} "
                        f"({exc.strerror}); pick another --render-cache or free space.") from None


def render_observations(world, sims: list[SimRun], runs: list[RunData], sim_config: SimConfig, seed: int,
                        settings: PerceptionSettings, map_path: str, workers: int | None = None,
                        cache_dir: str | None = None, needed: set[int] | None = None,
                        progress: Callable[[int], None] | None = None) -> tuple[list[RunData], PerceptionStats]:
    """`runs` with the observations of the drives in `needed` (all by default) replaced by
    rendered-and-perceived ones. `progress(n)` is called with frames done."""
    from seetree_appliance.sim.render.scene import Scene

    if settings.mode == "rendered" and not os.path.isfile(settings.model_path):
        raise DataError(f"--model {settings.model_path}: no such file. `make model` trains and writes "
                        "models/trunks.onnx; or pass --observations rendered-masks to use the renderer's masks.")
    needed = set(range(len(runs))) if needed is None else set(needed)
    model_digest = file_sha256(settings.model_path) if settings.mode == "rendered" else None
    map_digest = file_sha256(map_path)
    cache = Path(cache_dir) if cache_dir else None
    if cache is not None:
        try:
            cache.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DataError(f"--render-cache {cache}: cannot create it ({exc.strerror}).") from None
    packed: dict[int, dict[str, np.ndarray]] = {}
    todo = []
    for i in sorted(needed):
        if cache is not None:
            path = cache / f"{cache_key(map_digest, sim_config, seed, runs[i], settings, model_digest)}.npz"
            hit = _load_cached(path, runs[i])
            if hit is not None:
                packed[i] = hit
                if progress:
                    progress(len(runs[i]))
                continue
        todo.append(i)
    ms_r: list[float] = []
    ms_p: list[float] = []
    for i, data in packed.items():
        ms_r += list(data["ms"][0])
        ms_p += list(data["ms"][1])
    if todo:
        scene = Scene.from_world(world, np.random.default_rng([seed, 11]))
        _SHARED.clear()
        _SHARED.update(scene=scene, sim_config=sim_config, settings=settings, seed=seed,
                       poses={i: _run_poses(sims[i], sim_config.camera) for i in todo})
        jobs = [(i, k0, min(k0 + BLOCK_FRAMES, len(runs[i]))) for i in todo
                for k0 in range(0, len(runs[i]), BLOCK_FRAMES)]
        per_run: dict[int, dict[int, tuple[list, list, list, list]]] = {i: {} for i in todo}
        workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
        try:
            if workers == 1:
                results = map(_block, jobs)
                for res in results:
                    _collect(res, per_run, progress)
            else:
                with mp.get_context("fork").Pool(workers) as pool:
                    for res in pool.imap_unordered(_block, jobs):
                        _collect(res, per_run, progress)
        finally:
            _SHARED.clear()
        for i in todo:
            blocks = [per_run[i][k0] for k0 in sorted(per_run[i])]
            frames = [f for b in blocks for f in b[0]]
            r = [x for b in blocks for x in b[1]]
            p = [x for b in blocks for x in b[2]]
            data = _pack(frames)
            data["ms"] = np.array([r, p], float)
            data["vo_forward_m"] = np.array([x for b in blocks for x in b[3]], float)
            packed[i] = data
            ms_r += r
            ms_p += p
            if cache is not None:
                path = cache / f"{cache_key(map_digest, sim_config, seed, runs[i], settings, model_digest)}.npz"
                _save_cached(path, data)
    out = list(runs)
    detections = vo_failed = 0
    for i, data in packed.items():
        changes = dict(obs_start=data["obs_start"], obs_xy_m=data["obs_xy_m"], obs_width_m=data["obs_width_m"],
                       obs_is_post=data["obs_is_post"])
        if settings.visual_odometry:
            from seetree_appliance.odometry.increments import visual_increments

            imu = sims[i].imu
            changes["increments"] = {**runs[i].increments,
                                     "visual": visual_increments(runs[i].frame_t_s, data["vo_forward_m"], imu.t_s,
                                                                 imu.yaw_rad)}
            vo_failed += int(np.sum(~np.isfinite(data["vo_forward_m"][1:])))
        out[i] = replace(runs[i], **changes)
        detections += int(data["obs_start"][-1])
    frames = sum(len(runs[i]) for i in packed)
    stats = PerceptionStats(frames, detections, float(np.median(ms_r)) if ms_r else float("nan"),
                            float(np.median(ms_p)) if ms_p else float("nan"),
                            vo_failed / max(frames - len(packed), 1) if settings.visual_odometry else None)
    return out, stats


def _collect(res, per_run, progress) -> None:
    run_index, k0, frames, ms_r, ms_p, steps = res
    per_run[run_index][k0] = (frames, ms_r, ms_p, steps)
    if progress:
        progress(len(frames))
