"""The renderable scene behind a World: leaning trunk and post cylinders, canopy walls, ground.

Everything random about the scene's look (lean, colour, texture seeds, canopy height) is
drawn once from the injected generator, so the same world and seed always look the same and
a trunk keeps its look from frame to frame.

Cylinders are sheared, not rotated: every horizontal cross-section is a circle of the true
radius whose centre moves `lean_xy` metres per metre of height. The true width at any height
is then exactly the world's width, and the lean (a few degrees) is what a camera sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seetree_appliance.sim.world import World

TREE_HEIGHT_M = 2.2          # trunks continue into the canopy; the canopy wall hides the rest
POST_HEIGHT_M = 2.8          # trellis posts stand above the canopy
TREE_LEAN_SD_RAD = 0.035     # ~2 degrees per axis
POST_LEAN_SD_RAD = 0.012


@dataclass(frozen=True, eq=False)
class Scene:
    """Arrays in scene object order; `object_index` maps them back to the world's objects."""

    base_xy_m: np.ndarray       # (N, 2) map frame, where the axis meets the ground
    lean_xy: np.ndarray         # (N, 2) axis offset per metre of height
    radius_m: np.ndarray        # (N,)
    height_m: np.ndarray        # (N,)
    is_post: np.ndarray         # (N,) bool
    colour_rgb: np.ndarray      # (N, 3) linear RGB albedo
    texture_seed: np.ndarray    # (N,) int64
    object_index: np.ndarray    # (N,) int64
    row_point_xy_m: np.ndarray  # (R, 2) a point on each row line (canopy wall, soil strip)
    row_dir_xy: np.ndarray      # (R, 2) unit direction of each row
    row_extent_m: np.ndarray    # (R, 2) first/last position along each row line (canopy wall ends)
    canopy_bottom_m: np.ndarray  # (R,) mean height of the canopy's lower edge
    canopy_top_m: np.ndarray    # (R,)
    row_seed: np.ndarray        # (R,) int64
    ground_seed: int

    def __len__(self) -> int:
        return int(self.radius_m.size)

    @property
    def width_m(self) -> np.ndarray:
        return 2.0 * self.radius_m

    @classmethod
    def from_objects(cls, xy_m, width_m, is_post, rng: np.random.Generator,
                     row_points_xy_m=None, row_dirs_xy=None, lean: bool = True) -> Scene:
        """A scene from plain arrays (tests, single objects). No rows: no canopy, all grass."""
        xy = np.atleast_2d(np.asarray(xy_m, float)).reshape(-1, 2)
        n = xy.shape[0]
        post = np.broadcast_to(np.asarray(is_post, bool), (n,)).copy()
        width = np.broadcast_to(np.asarray(width_m, float), (n,)).copy()
        lean_sd = np.where(post, POST_LEAN_SD_RAD, TREE_LEAN_SD_RAD)[:, None]
        lean_xy = np.tan(rng.normal(0.0, 1.0, (n, 2)) * lean_sd) if lean else np.zeros((n, 2))
        colour = np.where(post[:, None], _post_colours(rng, n), _bark_colours(rng, n))
        rp = np.zeros((0, 2)) if row_points_xy_m is None else np.asarray(row_points_xy_m, float).reshape(-1, 2)
        rd = np.zeros((0, 2)) if row_dirs_xy is None else np.asarray(row_dirs_xy, float).reshape(-1, 2)
        rd = rd / np.maximum(np.linalg.norm(rd, axis=1, keepdims=True), 1e-12)
        r = rp.shape[0]
        extent = _row_extents(xy, rp, rd)
        bottom = rng.uniform(0.7, 0.95, r)
        top = bottom + rng.uniform(1.6, 2.2, r)
        arrays = {"base_xy_m": xy, "lean_xy": lean_xy, "radius_m": width / 2, "height_m": np.where(post, POST_HEIGHT_M,
                      TREE_HEIGHT_M), "is_post": post, "colour_rgb": colour,
                      "texture_seed": rng.integers(0, 2 ** 31, n), "object_index": np.arange(n, dtype=np.int64),
                      "row_point_xy_m": rp, "row_dir_xy": rd, "row_extent_m": extent, "canopy_bottom_m": bottom, "canopy_top_m": top,
                      "row_seed": rng.integers(0, 2 ** 31, r)}
        for arr in arrays.values():
            arr.setflags(write=False)
        return cls(**arrays, ground_seed=int(rng.integers(0, 2 ** 31)))

    @classmethod
    def from_world(cls, world: World, rng: np.random.Generator) -> Scene:
        """The world's true trunks and posts, with a canopy wall along each fitted row line."""
        points = world.from_block(np.zeros(len(world.row_a_m)), world.row_a_m)
        ahead = world.from_block(np.ones(len(world.row_a_m)), world.row_a_m + world.row_b)
        return cls.from_objects(world.xy_m, world.width_m, world.is_post, rng, points, ahead - points)


def _row_extents(xy: np.ndarray, points: np.ndarray, dirs: np.ndarray, near_m: float = 0.6,
                 overhang_m: float = 0.5) -> np.ndarray:
    """Along-row span of the objects within `near_m` of each row line, plus an overhang."""
    out = np.zeros((points.shape[0], 2))
    for j, (p, d) in enumerate(zip(points, dirs)):
        rel = xy - p
        along = rel @ d
        on_row = np.abs(rel @ np.array([-d[1], d[0]])) < near_m
        if on_row.any():
            out[j] = along[on_row].min() - overhang_m, along[on_row].max() + overhang_m
    return out


def _bark_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """Grey-brown bark, varied in hue and brightness per trunk."""
    base = np.array([0.30, 0.22, 0.15])
    hue = rng.normal(0.0, 0.035, (n, 3)) + np.array([0.0, -0.01, -0.02]) * rng.random((n, 1))
    return np.clip(base * rng.uniform(0.7, 1.25, (n, 1)) + hue, 0.04, 0.7)


def _post_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """Weathered grey wood or concrete: lighter and less saturated than bark."""
    grey = rng.uniform(0.38, 0.55, (n, 1))
    return np.clip(grey * np.array([1.0, 0.97, 0.92]) + rng.normal(0.0, 0.02, (n, 3)), 0.1, 0.8)
