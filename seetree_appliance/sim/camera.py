"""Trunk observations per camera frame, as the perception module reports them.

Pinhole camera on the vehicle (lever arm and yaw from [camera]) facing right of travel.
Camera optical frame: Z along the optical axis, X to the image right; pixel u = W/2 + fx X/Z,
fx = (W/2) / tan(hfov/2), the same uniform scaling as the original width pipeline.

A map object is observed in a frame when, in order: it is in front of the camera; nearer
objects cover at most `occlusion_max_covered_frac` of its angular interval; its measured
mask lies in the image with at most `edge_max_mask_frac` of it in the edge zones; its
measured depth is within [min_depth_m, max_depth_m); it survives random occlusion by
leaves/grass and the detection probability. Reported: position in the VEHICLE frame (x
forward, y left, m; lever arm applied back), width (m), image x (px), class (0 tree, 1 post),
depth along the optical axis (m) and the true object index (-1 for false positives).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from seetree_appliance.sim.config import CameraConfig, WidthErrorConfig
from seetree_appliance.sim.world import World

CLASS_TREE, CLASS_POST = 0, 1
FALSE_POSITIVE = -1


@dataclass(frozen=True)
class Intrinsics:
    width_px: int
    fx_px: float
    cx_px: float

    @classmethod
    def from_config(cls, cam: CameraConfig) -> "Intrinsics":
        w = cam.image_width_px
        return cls(w, (w / 2) / np.tan(np.radians(cam.hfov_deg) / 2), w / 2)


@dataclass(frozen=True, eq=False)
class TrunkObservations:
    """Observations flattened over frames (CSR): frame i owns rows offsets[i]:offsets[i+1]."""

    offsets: np.ndarray         # (F+1,) int64
    frame: np.ndarray           # (M,) int64 frame index
    xy_m: np.ndarray            # (M, 2) vehicle frame: x forward, y left
    width_m: np.ndarray         # (M,)
    image_x_px: np.ndarray      # (M,) int32, 0..W-1
    depth_m: np.ndarray         # (M,) measured depth along the optical axis
    cls: np.ndarray             # (M,) int8: 0 tree, 1 post (as reported)
    object_index: np.ndarray    # (M,) int64 index into the map/world objects, -1 false positive


def _within_frame_pairs(frame: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """All ordered pairs (a, b) of candidates sharing a frame (`frame` sorted), a != b."""
    counts = np.bincount(frame, minlength=n_frames)
    starts = np.cumsum(counts) - counts
    rep = counts[frame]
    a = np.repeat(np.arange(frame.size), rep)
    within = np.arange(a.size) - np.repeat(np.cumsum(rep) - rep, rep)
    b = starts[frame][a] + within
    keep = a != b
    return a[keep], b[keep]


def _to_vehicle(z_m: np.ndarray, u_px: np.ndarray, intr: Intrinsics, cam: CameraConfig) -> np.ndarray:
    from seetree_appliance.perception.width.geometry import camera_to_vehicle

    x_right = (u_px - intr.cx_px) * z_m / intr.fx_px
    return camera_to_vehicle(x_right, z_m, cam.mount_x_m, cam.mount_y_m, math.radians(cam.mount_yaw_deg))


def width_error_m(u_px: np.ndarray, intr: Intrinsics, w: WidthErrorConfig) -> np.ndarray:
    """Deterministic part of the width error: intercept + image-position term."""
    return w.intercept_m + w.image_edge_error_m * np.abs(u_px - intr.cx_px) / (intr.width_px / 2)


def simulate_trunk_observations(poses: dict[str, np.ndarray], world: World, cam: CameraConfig,
                                widths: WidthErrorConfig, rng: np.random.Generator) -> TrunkObservations:
    """Observations in each frame; `poses` from sensors.camera_poses at the frame times."""
    intr = Intrinsics.from_config(cam)
    n_frames = poses["cam_x_m"].size
    cam_xy = np.column_stack([poses["cam_x_m"], poses["cam_y_m"]])
    reach = cam.max_depth_m / np.cos(np.radians(min(cam.hfov_deg, 170.0)) / 2) + \
        float(world.width_m.max(initial=0.0)) + 0.5
    lists = world.kdtree.query_ball_point(cam_xy, r=reach) if n_frames else []
    counts = np.fromiter(map(len, lists), np.int64, n_frames)
    obj = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(counts.sum()))
    fr = np.repeat(np.arange(n_frames), counts)
    rel = world.xy_m[obj] - cam_xy[fr]
    psi = poses["cam_yaw_rad"][fr]
    z = rel[:, 0] * np.cos(psi) + rel[:, 1] * np.sin(psi)
    x_right = rel[:, 0] * np.sin(psi) - rel[:, 1] * np.cos(psi)
    front = z > 0.05
    fr, obj, z, x_right = fr[front], obj[front], z[front], x_right[front]
    dist = np.hypot(z, x_right)
    true_w = world.width_m[obj]
    half = np.arcsin(np.clip(true_w / 2 / dist, 0.0, 1.0))
    bearing = np.arctan2(x_right, z)
    # Occlusion by nearer objects in the same frame (fraction of the angular interval covered).
    a, b = _within_frame_pairs(fr, n_frames)
    nearer = dist[b] < dist[a]
    a, b = a[nearer], b[nearer]
    overlap = np.clip(np.minimum(bearing[a] + half[a], bearing[b] + half[b]) -
                      np.maximum(bearing[a] - half[a], bearing[b] - half[b]), 0.0, None)
    covered = np.bincount(a, weights=overlap, minlength=fr.size) / np.maximum(2 * half, 1e-12)
    # Measurements (drawn for every candidate so that the streams do not depend on gating).
    m = fr.size
    b_meas = bearing + rng.normal(0.0, cam.bearing_noise_sd_rad, m)
    u = intr.cx_px + intr.fx_px * np.tan(np.clip(b_meas, -1.55, 1.55))
    z_meas = z + cam.depth_bias_m + rng.normal(0.0, 1.0, m) * cam.depth_noise_sd_m_per_m2 * z ** 2
    w_px = intr.fx_px * true_w / z
    lo, hi = u - w_px / 2, u + w_px / 2
    vis = np.clip(np.minimum(hi, intr.width_px) - np.maximum(lo, 0.0), 0.0, None)
    edge = cam.edge_zone_frac * intr.width_px
    in_edge = np.clip(np.minimum(hi, edge) - np.maximum(lo, 0.0), 0.0, None) + \
        np.clip(np.minimum(hi, intr.width_px) - np.maximum(lo, intr.width_px - edge), 0.0, None)
    detected = rng.random(m) < cam.detection_prob
    not_hidden = rng.random(m) >= cam.random_occlusion_prob
    misclass = rng.random(m)
    run_bias = rng.normal(0.0, widths.tree_bias_sd_m * np.sqrt(1.0 - widths.tree_bias_persistent_frac),
                          world.width_m.size)
    glitch = rng.random(m) < widths.frame_glitch_prob
    frame_noise = rng.normal(0.0, 1.0, m) * np.where(glitch, widths.frame_glitch_sd_m, widths.frame_noise_sd_m)
    keep = ((covered <= cam.occlusion_max_covered_frac) & (vis > 0) & (u >= 0) & (u < intr.width_px) &
            (in_edge <= cam.edge_max_mask_frac * np.maximum(vis, 1e-12)) &
            (z_meas >= cam.min_depth_m) & (z_meas < cam.max_depth_m) & detected & not_hidden)
    post = world.is_post[obj]
    cls = np.where(post, np.where(misclass < cam.post_misclass_prob, CLASS_TREE, CLASS_POST),
                   np.where(misclass < cam.tree_misclass_prob, CLASS_POST, CLASS_TREE)).astype(np.int8)
    width = (true_w + world.width_bias_m[obj] + run_bias[obj] + width_error_m(u, intr, widths) + frame_noise)
    k = keep
    det = dict(frame=fr[k], u=u[k], z=z_meas[k], width=width[k], cls=cls[k], obj=obj[k])
    fp = _false_positives(n_frames, cam, intr, rng)
    merged = {key: np.concatenate([det[key], fp[key]]) for key in det}
    order = np.lexsort((merged["u"], merged["frame"]))
    merged = {key: val[order] for key, val in merged.items()}
    offsets = np.zeros(n_frames + 1, np.int64)
    offsets[1:] = np.cumsum(np.bincount(merged["frame"], minlength=n_frames))
    out = TrunkObservations(
        offsets=offsets, frame=merged["frame"].astype(np.int64),
        xy_m=_to_vehicle(merged["z"], merged["u"], intr, cam),
        width_m=np.maximum(merged["width"], widths.min_width_m),
        image_x_px=np.clip(np.floor(merged["u"]), 0, intr.width_px - 1).astype(np.int32),
        depth_m=merged["z"], cls=merged["cls"].astype(np.int8), object_index=merged["obj"].astype(np.int64))
    for value in vars(out).values():
        value.setflags(write=False)
    return out


def _false_positives(n_frames: int, cam: CameraConfig, intr: Intrinsics,
                     rng: np.random.Generator) -> dict[str, np.ndarray]:
    counts = rng.poisson(cam.false_positive_rate_per_frame, n_frames)
    n = int(counts.sum())
    edge = cam.edge_zone_frac * intr.width_px
    frame = np.repeat(np.arange(n_frames), counts)
    u = rng.uniform(edge, intr.width_px - edge, n)
    z = rng.uniform(max(cam.min_depth_m, 0.25 * cam.max_depth_m), cam.max_depth_m, n)  # clutter in view
    width = np.clip(rng.normal(cam.false_positive_width_mean_m, cam.false_positive_width_sd_m, n), 0.01, 0.5)
    cls = np.where(rng.random(n) < cam.false_positive_post_prob, CLASS_POST, CLASS_TREE).astype(np.int8)
    return dict(frame=frame, u=u, z=z, width=width, cls=cls, obj=np.full(n, FALSE_POSITIVE, np.int64))
