"""Render what a sideways D435 sees of a Scene: BGR colour, depth (mm) and per-instance truth.

Per frame, only the objects near the camera and inside its horizontal field of view are
handed to the numba kernel, each with the image columns its silhouette can cover, so a
pixel tests one or two cylinders rather than the whole orchard.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seetree_appliance.sim.render import kernels
from seetree_appliance.sim.render.config import RenderConfig
from seetree_appliance.sim.render.noise import NOISE_TABLE
from seetree_appliance.sim.render.scene import Scene

CLASS_NAMES = ("tree", "post")     # class ids as in the map and the width pipeline: 0 tree, 1 post


@dataclass(frozen=True)
class CameraPose:
    """Optical centre in the map frame and the optical axis' heading (rad, CCW from map x)."""

    x_m: float
    y_m: float
    yaw_rad: float
    height_m: float | None = None   # None: the RenderConfig's camera_height_m


@dataclass(frozen=True)
class InstanceTruth:
    instance_id: int                # value in RenderedFrame.instance_id
    object_index: int               # index into the world's (map's) objects
    class_id: int                   # 0 tree, 1 post
    width_m: float                  # true diameter
    x_position_px: float            # trunk axis column at the reference row (pixel centres at integers)
    depth_m: float                  # z of the axis at the reference row
    pixel_count: int                # visible pixels in the instance mask

    @property
    def class_name(self) -> str:
        return CLASS_NAMES[self.class_id]


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    bgr: np.ndarray                 # (H, W, 3) uint8, OpenCV channel order
    depth_mm: np.ndarray            # (H, W) uint16, z in mm, 0 = no data
    instance_id: np.ndarray         # (H, W) int32, 0 = no trunk/post
    instances: tuple[InstanceTruth, ...]
    pose: CameraPose
    reference_row_px: int


def _light_vector(cfg: RenderConfig) -> np.ndarray:
    li = cfg.lighting
    ce = np.cos(li.sun_elevation_rad)
    sun_dir = [ce * np.cos(li.sun_azimuth_rad), ce * np.sin(li.sun_azimuth_rad), np.sin(li.sun_elevation_rad)]
    return np.array([li.ambient, li.sun, *sun_dir, li.shadow_strength, *li.tint, *li.sky_top,
                     *li.sky_horizon, *li.haze, li.haze_distance_m], float)


def _depth_vector(cfg: RenderConfig) -> np.ndarray:
    return np.array([cfg.max_range_m, cfg.min_range_m, cfg.depth_noise_sd_m_per_m2, cfg.edge_hole_prob,
                     cfg.edge_jump_m, cfg.dark_luma, cfg.dark_hole_prob, cfg.thin_hole_prob,
                     cfg.leaf_hole_prob, cfg.dropout_prob, cfg.scene_range_m], float)


class Renderer:
    """Renders one Scene with one RenderConfig; reuse it for every frame of a sequence."""

    def __init__(self, scene: Scene, config: RenderConfig | None = None) -> None:
        self.scene = scene
        self.config = config or RenderConfig()
        self._light = _light_vector(self.config)
        self._depth = _depth_vector(self.config)
        intr = self.config.intrinsics
        shape = (intr.height_px, intr.width_px)
        self._zbuf = np.empty(shape, np.float32)
        self._kind = np.empty(shape, np.int8)
        self._luma = np.empty(shape, np.float32)

    def _camera(self, pose: CameraPose):
        oz = self.config.camera_height_m if pose.height_m is None else float(pose.height_m)
        fwd = np.array([np.cos(pose.yaw_rad), np.sin(pose.yaw_rad)])
        right = np.array([fwd[1], -fwd[0]])
        return np.array([pose.x_m, pose.y_m]), oz, fwd, right

    def select(self, pose: CameraPose) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Scene indices that can appear in the image, and the [first, last] column and row each
        can cover (conservative bounds from the two ends of its axis, widened by the radius)."""
        sc, intr = self.scene, self.config.intrinsics
        o, oz, fwd, right = self._camera(pose)
        reach = sc.height_m * np.hypot(sc.lean_xy[:, 0], sc.lean_xy[:, 1]) + sc.radius_m
        rel0 = sc.base_xy_m - o
        near = np.flatnonzero((np.hypot(rel0[:, 0], rel0[:, 1]) < self.config.scene_range_m + reach)
                              & (rel0 @ fwd > -reach))
        if near.size == 0:
            return near, near, near, near, near
        r = sc.radius_m[near][:, None]
        ends = np.stack([rel0[near], rel0[near] + sc.lean_xy[near] * sc.height_m[near][:, None]], axis=1)
        z = ends @ fwd                                          # (n, 2) forward of the two axis ends
        x = ends @ right
        close = (z - r).min(axis=1) < 0.05
        zs = np.maximum(z - r, 0.05)
        zf = z + r
        lo = intr.cx_px + intr.fx_px * np.minimum((x - r) / zs, (x - r) / zf).min(axis=1)
        hi = intr.cx_px + intr.fx_px * np.maximum((x + r) / zs, (x + r) / zf).max(axis=1)
        lo = np.where(close, 0, np.floor(lo) - 1)
        hi = np.where(close, intr.width_px - 1, np.ceil(hi) + 1)
        z_near, z_far = zs.min(axis=1), zf.max(axis=1)
        top_m = oz - sc.height_m[near]                         # object top relative to the camera
        row_lo = intr.cy_px + intr.fy_px * np.where(top_m < 0, top_m / z_near, top_m / z_far)
        row_hi = intr.cy_px + intr.fy_px * oz / z_near
        row_lo = np.where(close, 0, np.floor(row_lo) - 1)
        row_hi = np.where(close, intr.height_px - 1, np.ceil(row_hi) + 1)
        keep = (hi >= 0) & (lo <= intr.width_px - 1) & ((z + r).max(axis=1) > 0.05)
        lo = np.clip(lo, 0, intr.width_px - 1).astype(np.int64)
        hi = np.clip(hi, 0, intr.width_px - 1).astype(np.int64)
        row_lo = np.clip(row_lo, 0, intr.height_px - 1).astype(np.int64)
        row_hi = np.clip(row_hi, 0, intr.height_px - 1).astype(np.int64)
        return near[keep], lo[keep], hi[keep], row_lo[keep], row_hi[keep]

    def render(self, pose: CameraPose, frame_seed: int = 0) -> RenderedFrame:
        sc, cfg, intr = self.scene, self.config, self.config.intrinsics
        sel, lo, hi, row_lo, row_hi = self.select(pose)
        _, oz, _, _ = self._camera(pose)
        truth_axis = self._axis_at_row(pose, sel, cfg.reference_row_px)
        thin = intr.fx_px * sc.width_m[sel] / np.maximum(truth_axis[1], 0.05) < cfg.thin_px
        shape = (intr.height_px, intr.width_px)
        bgr = np.empty(shape + (3,), np.uint8)
        depth_mm = np.empty(shape, np.uint16)
        inst = np.empty(shape, np.int32)
        rows = self._rows_near(pose)
        c = lambda a: np.ascontiguousarray(a)
        kernels.render_kernel(
            intr.width_px, intr.height_px, float(intr.fx_px), float(intr.fy_px), float(intr.cx_px),
            float(intr.cy_px), float(pose.x_m), float(pose.y_m), float(oz), float(pose.yaw_rad),
            c(sc.base_xy_m[sel, 0]), c(sc.base_xy_m[sel, 1]), c(sc.lean_xy[sel, 0]), c(sc.lean_xy[sel, 1]),
            c(sc.radius_m[sel]), c(sc.height_m[sel]), c(sc.colour_rgb[sel]), c(sc.texture_seed[sel]),
            c(sc.is_post[sel]), lo, hi, row_lo, row_hi, thin,
            c(sc.row_point_xy_m[rows, 0]), c(sc.row_point_xy_m[rows, 1]), c(sc.row_dir_xy[rows, 0]),
            c(sc.row_dir_xy[rows, 1]), c(sc.row_extent_m[rows, 0]), c(sc.row_extent_m[rows, 1]),
            c(sc.canopy_bottom_m[rows]), c(sc.canopy_top_m[rows]), c(sc.row_seed[rows]),
            int(sc.ground_seed), self._light, self._depth, int(frame_seed) & 0x7FFFFFFF, NOISE_TABLE,
            bgr, depth_mm, inst, self._zbuf, self._kind, self._luma)
        counts = np.bincount(inst.ravel(), minlength=sel.size + 1)
        instances = tuple(
            InstanceTruth(i + 1, int(sc.object_index[k]), int(sc.is_post[k]), float(sc.width_m[k]),
                          float(truth_axis[0][i]), float(truth_axis[1][i]), int(counts[i + 1]))
            for i, k in enumerate(sel) if counts[i + 1] > 0)
        return RenderedFrame(bgr, depth_mm, inst, instances, pose, cfg.reference_row_px)

    def _rows_near(self, pose: CameraPose) -> np.ndarray:
        """Rows whose line passes within the scene range: the others are lost in the haze."""
        sc = self.scene
        rel = np.array([pose.x_m, pose.y_m]) - sc.row_point_xy_m
        across = np.abs(rel[:, 0] * -sc.row_dir_xy[:, 1] + rel[:, 1] * sc.row_dir_xy[:, 0])
        return np.flatnonzero(across < self.config.scene_range_m)

    def _axis_at_row(self, pose: CameraPose, sel: np.ndarray, row_px: int) -> tuple[np.ndarray, np.ndarray]:
        """(column px, z m) where each selected axis crosses image row `row_px`.

        The axis point at height s projects to row cy + fy (oz - s) / z(s), with z(s) linear in
        s; solving for the row gives s in closed form (clipped to the object's height)."""
        sc, intr = self.scene, self.config.intrinsics
        o, oz, fwd, right = self._camera(pose)
        rel = sc.base_xy_m[sel] - o
        lean = sc.lean_xy[sel]
        z0, zl = rel @ fwd, lean @ fwd
        x0, xl = rel @ right, lean @ right
        dv = row_px - intr.cy_px
        s = (intr.fy_px * oz - dv * z0) / (dv * zl + intr.fy_px)
        s = np.clip(s, 0.0, sc.height_m[sel])
        z = z0 + s * zl
        x_px = intr.cx_px + intr.fx_px * (x0 + s * xl) / np.maximum(z, 1e-6)
        return x_px, z
