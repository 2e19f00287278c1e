"""The driven area: which map objects a drive had inside the camera's usable view.

An object is in view at a frame when its axis lies in front of the camera, its nearest surface
is closer than the width pipeline's depth filter (`max_depth_m`, 2 m), and its silhouette is
inside the image minus the edge filter's zones (the pipeline drops trunks there). An object in
view in at least `min_frames` frames was driven past: `seetree map update` reports it missing
when it was not seen, and leaves every other object untouched; `seetree map compare` counts
the trees found among those. Occlusion by nearer trunks or leaves is not modelled: an object
in view may still have been hidden.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

MIN_DEPTH_M = 0.3  # the D435 sees nothing nearer


def view_counts(obj_xy_m: np.ndarray, obj_width_m: np.ndarray, camera_xy_m: np.ndarray, camera_yaw_rad: np.ndarray,
                width_px: int, fx_px: float, cx_px: float, max_depth_m: float,
                edge_fraction: float) -> np.ndarray:
    """Frames in which each object was in the usable view."""
    obj = np.asarray(obj_xy_m, float)
    counts = np.zeros(len(obj), np.int64)
    if len(obj) == 0 or len(camera_xy_m) == 0:
        return counts
    radius = 0.5 * np.asarray(obj_width_m, float)
    half_fov = math.atan(max(cx_px, width_px - cx_px) / fx_px)
    reach = (max_depth_m + 0.2) / max(math.cos(half_fov), 0.05)
    lo_px, hi_px = edge_fraction * width_px, (1.0 - edge_fraction) * width_px
    tree = cKDTree(obj)
    near = tree.query_ball_point(np.asarray(camera_xy_m, float), reach)
    for k, idx in enumerate(near):
        if not idx:
            continue
        idx = np.asarray(idx)
        c, s = math.cos(camera_yaw_rad[k]), math.sin(camera_yaw_rad[k])
        rel = obj[idx] - camera_xy_m[k]
        z = rel[:, 0] * c + rel[:, 1] * s
        x = rel[:, 0] * s - rel[:, 1] * c  # image right
        front = z > MIN_DEPTH_M
        zz = np.where(front, z, 1.0)
        u = cx_px + fx_px * x / zz
        half_px = fx_px * radius[idx] / zz
        inside = front & (z - radius[idx] < max_depth_m) & (u - half_px >= lo_px) & (u + half_px <= hi_px)
        counts[idx[inside]] += 1
    return counts
