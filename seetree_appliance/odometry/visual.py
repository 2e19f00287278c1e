"""Visual odometry from a sideways RGB-D camera: the along-track translation per frame.

The paper's method (REFERENCE.md §3.1): keypoints and descriptors on the colour frame (SIFT,
or ORB here as a faster option), ratio-test matches to the previous frame, 3-D points of the
previous frame from its median-filtered depth image and the intrinsics, then
`cv2.solvePnPRansac` against the current keypoints. The translation along the vehicle's
direction of travel is what feeds `increments.visual_increments` (NaN where a frame failed).

Conventions. `solvePnPRansac` returns R, t with P_current = R·P_previous + t (camera
coordinates, metres). The camera's own displacement, its current centre seen from the
previous camera frame, is c = −Rᵀ·t; the along-track step is forward·c, with `forward` the
vehicle's forward unit vector in camera coordinates (`VisualOdometryParams.forward_axis_in_camera`;
−x for a camera facing right of travel, +x facing left; derivation in `visual_params`).
Moving forward gives a positive step.

Quirks of the original fixed here:
1. First frame: the original returned None, and any exception reset the node. Here every
   frame returns a `VisualStep`; the first (and the one after an unusable frame) has status
   FIRST_FRAME and a NaN step, which `visual_increments` sets to 0 at index 0 and bridges
   elsewhere.
2. Failures raised (fewer than two neighbours unpacked in the ratio test, `None` descriptors)
   or passed silently (any non-empty inlier set accepted). Here each failure is a NaN step
   with a status and a detail string, and at least `min_inliers` inliers are required.
3. Axis and sign: the original kept tvec_x, the translation of the scene in the current
   camera, as the robot's motion. That is the camera's displacement only without rotation,
   and only for a camera facing right. Here the displacement is −Rᵀ·t projected on an
   explicit, configurable forward axis, so a yaw between frames does not leak lateral
   motion into the along-track step, and a camera facing left works by configuration.
4. Depth was resized with bilinear interpolation, which invents depths between a trunk and
   the background; here depth is resized with nearest neighbour.
5. Keypoint pixels were truncated to integers (a 0.5 px bias, ~1 mm at 1.5 m on half-size
   frames); here the sub-pixel positions are used, and depth is read at the nearest pixel.
6. Depth outside [min_depth_m, max_depth_m] is skipped as well as 0, and the depth unit
   comes from the intrinsics (`depth_scale_m_per_unit`) rather than a hard-coded /1000.
   Keypoints within `depth_edge_px` of a depth step (a silhouette: a jump between
   neighbouring pixels) or a hole are skipped too: they are not fixed points of the scene.
   The remaining depths are averaged over `depth_mean_px` (D435 noise on the 3-D points
   shortens the PnP step: the yaw absorbs part of the translation).
7. No plausibility check: a step above `max_step_m` is now reported as IMPLAUSIBLE_STEP.
8. Intrinsics: hard-coded 848x480 values were applied to any frame size. Here frames must
   match the given `Intrinsics`, which are scaled with the images.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, replace
from enum import Enum

import cv2
import numpy as np

from seetree_appliance.odometry.visual_features import FeatureMatcher, Features
from seetree_appliance.odometry.visual_params import VisualOdometryParams
from seetree_appliance.perception.width.geometry import Intrinsics

_NEIGHBOURS = np.ones((3, 3), np.uint8)  # the depth-step test compares each pixel with its 8 neighbours


class VoStatus(str, Enum):  # not StrEnum: the package supports Python 3.10
    def __str__(self) -> str:
        return self.value

    OK = "ok"
    FIRST_FRAME = "first_frame"  # no previous frame to compare with
    BAD_FRAME = "bad_frame"  # wrong size or type for the intrinsics
    TOO_FEW_MATCHES = "too_few_matches"  # textureless, blurred, or a different scene
    TOO_FEW_DEPTHS = "too_few_depths"  # matched points without valid depth
    PNP_FAILED = "pnp_failed"
    TOO_FEW_INLIERS = "too_few_inliers"
    IMPLAUSIBLE_STEP = "implausible_step"


@dataclass(frozen=True, eq=False)  # eq=False: arrays do not compare to one bool
class VisualStep:
    """Motion from the previous frame to this one. On failure `along_track_m` is NaN and
    the pose fields are None; `inliers` is the health figure (0 when PnP did not run)."""

    along_track_m: float
    status: VoStatus
    inliers: int = 0
    matches: int = 0
    valid_depths: int = 0
    rotation: np.ndarray | None = None  # R, 3x3: P_current = R·P_previous + t
    translation_m: np.ndarray | None = None  # t, (3,)
    camera_displacement_m: np.ndarray | None = None  # −Rᵀ·t: current camera centre in previous frame
    elapsed_ms: float = 0.0
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status is VoStatus.OK


@dataclass(frozen=True, eq=False)
class _Prepared:
    depth_m: np.ndarray  # float32, median-filtered, 0 where invalid
    features: Features


class VisualOdometry:
    """Frame-to-frame visual odometry. Not thread-safe: one owner calls `step` in order."""

    def __init__(self, intrinsics: Intrinsics, params: VisualOdometryParams | None = None) -> None:
        self.params = params or VisualOdometryParams()
        self.intrinsics = intrinsics
        self.work_intrinsics = intrinsics if self.params.image_scale == 1.0 else intrinsics.scaled(self.params.image_scale)
        self._camera_matrix = np.array([[self.work_intrinsics.fx_px, 0.0, self.work_intrinsics.cx_px],
                                        [0.0, self.work_intrinsics.fy_px, self.work_intrinsics.cy_px],
                                        [0.0, 0.0, 1.0]])
        self._pnp_flag = cv2.SOLVEPNP_EPNP if self.params.pnp_method == "epnp" else cv2.SOLVEPNP_ITERATIVE
        self._matcher = FeatureMatcher(self.params)
        self._previous: _Prepared | None = None

    def reset(self) -> None:
        """Forget the previous frame (e.g. after a pause); the next step is FIRST_FRAME."""
        self._previous = None

    def step(self, colour: np.ndarray, depth: np.ndarray) -> VisualStep:
        """One frame: colour (H, W, 3) uint8 or (H, W) grey, depth (H, W) uint16 in
        `intrinsics.depth_scale_m_per_unit`, aligned to colour. Never raises on bad data."""
        t0 = time.perf_counter()
        problem = self._frame_problem(colour, depth)
        if problem:
            self._previous = None  # a gap: the next step would span two frame intervals
            return self._finish(t0, VisualStep(math.nan, VoStatus.BAD_FRAME, detail=problem))
        current = self._prepare(colour, depth)
        previous, self._previous = self._previous, current
        if previous is None:
            return self._finish(t0, VisualStep(math.nan, VoStatus.FIRST_FRAME, detail="no previous frame"))
        return self._finish(t0, self._relative_motion(previous, current))

    # -- per-frame steps ---------------------------------------------------------------------

    def _frame_problem(self, colour: np.ndarray, depth: np.ndarray) -> str:
        size = (self.intrinsics.height_px, self.intrinsics.width_px)
        colour, depth = np.asarray(colour), np.asarray(depth)
        if colour.dtype != np.uint8 or colour.shape[:2] != size or colour.ndim not in (2, 3):
            return f"colour must be uint8 {size[1]}x{size[0]} for these intrinsics (got {colour.dtype} {colour.shape})"
        if colour.ndim == 3 and colour.shape[2] != 3:
            return f"colour must have 3 channels (got {colour.shape[2]})"
        if depth.dtype != np.uint16 or depth.shape != size:
            return f"depth must be uint16 {size[1]}x{size[0]} aligned to colour (got {depth.dtype} {depth.shape})"
        return ""

    def _prepare(self, colour: np.ndarray, depth: np.ndarray) -> _Prepared:
        colour, depth = np.ascontiguousarray(colour), np.ascontiguousarray(depth)  # OpenCV needs it
        gray = colour if colour.ndim == 2 else cv2.cvtColor(colour, cv2.COLOR_RGB2GRAY)
        if self.params.image_scale != 1.0:
            size = (self.work_intrinsics.width_px, self.work_intrinsics.height_px)
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
            # Nearest neighbour: interpolating depth invents points between trunk and background.
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        if self.params.depth_median_px:
            depth = cv2.medianBlur(depth, self.params.depth_median_px)
        depth_m = depth.astype(np.float32) * np.float32(self.intrinsics.depth_scale_m_per_unit)
        invalid = (depth_m < self.params.min_depth_m) | (depth_m > self.params.max_depth_m)
        if self.params.depth_edge_px:
            invalid |= self._depth_edges(depth_m)
        depth_m[invalid] = 0.0
        if self.params.depth_mean_px:
            depth_m = self._local_mean(depth_m)
        return _Prepared(depth_m, self._matcher.detect(gray))

    def _local_mean(self, depth_m: np.ndarray) -> np.ndarray:
        """Each valid depth replaced by the mean of the valid depths in its window (holes,
        silhouettes and out-of-range pixels, all 0 here, take no part and stay 0)."""
        size = (self.params.depth_mean_px, self.params.depth_mean_px)
        valid = (depth_m > 0.0).astype(np.float32)
        total = cv2.boxFilter(depth_m, -1, size, normalize=False)
        count = cv2.boxFilter(valid, -1, size, normalize=False)
        return np.where(valid > 0.0, total / np.maximum(count, 1.0), 0.0).astype(np.float32)

    def _depth_edges(self, depth_m: np.ndarray) -> np.ndarray:
        """Pixels near a depth step (or a hole). A corner on a trunk's silhouette is where the
        trunk and the background meet in the image, not a point on either: it slides with the
        parallax (in the tests it biased ORB's steps by about −1 mm in 40 mm).

        A step is a jump between neighbouring pixels (3×3 spread) above `depth_edge_fraction`
        of z; every pixel within the `depth_edge_px` window of one is dropped. The spread is
        taken over neighbours, not over the whole window: over 11 px, a smooth slanted surface
        (the ground seen from 0.6 m, whose z grows by z²/(fy·h) per row) and D435 noise on far
        surfaces both exceed 5 % of z, which dropped every depth beyond ~1 m of ground and
        most of the far canopy on rendered row traversals."""
        step_m = cv2.dilate(depth_m, _NEIGHBOURS) - cv2.erode(depth_m, _NEIGHBOURS)
        steps = (step_m > self.params.depth_edge_fraction * depth_m).astype(np.uint8)
        window = np.ones((self.params.depth_edge_px, self.params.depth_edge_px), np.uint8)
        return cv2.dilate(steps, window) > 0

    def _relative_motion(self, previous: _Prepared, current: _Prepared) -> VisualStep:
        p = self.params
        prev_idx, curr_idx = self._matcher.match(previous.features, current.features)
        matches = len(prev_idx)
        if matches < p.min_matches:
            return VisualStep(math.nan, VoStatus.TOO_FEW_MATCHES, matches=matches,
                              detail=f"{matches} ratio-test matches, need {p.min_matches} "
                                     f"({len(previous.features)} and {len(current.features)} keypoints)")
        object_m, valid = self._back_project(previous.features.points_px[prev_idx], previous.depth_m)
        n_valid = int(valid.sum())
        if n_valid < p.min_valid_depths:
            return VisualStep(math.nan, VoStatus.TOO_FEW_DEPTHS, matches=matches, valid_depths=n_valid,
                              detail=f"{n_valid} of {matches} matches have depth in "
                                     f"[{p.min_depth_m}, {p.max_depth_m}] m, need {p.min_valid_depths}")
        image_px = current.features.points_px[curr_idx][valid].astype(np.float64)
        return self._solve(object_m[valid], image_px, matches, n_valid)

    def _back_project(self, points_px: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """3-D points (N, 3) in the previous camera frame and which of them have valid depth."""
        k = self.work_intrinsics
        h, w = depth_m.shape
        # Intrinsics convention: the centre of pixel column u is at u, so round to the nearest.
        cols = np.clip(np.rint(points_px[:, 0]).astype(np.intp), 0, w - 1)
        rows = np.clip(np.rint(points_px[:, 1]).astype(np.intp), 0, h - 1)
        z = depth_m[rows, cols].astype(np.float64)
        x = (points_px[:, 0] - k.cx_px) * z / k.fx_px
        y = (points_px[:, 1] - k.cy_px) * z / k.fy_px
        return np.column_stack([x, y, z]), z > 0.0

    def _solve(self, object_m: np.ndarray, image_px: np.ndarray, matches: int, n_valid: int) -> VisualStep:
        p = self.params
        counts = {"matches": matches, "valid_depths": n_valid}
        try:
            found, rvec, tvec, inliers = cv2.solvePnPRansac(
                object_m, image_px, self._camera_matrix, None, iterationsCount=p.pnp_iterations,
                reprojectionError=p.pnp_reprojection_error_px, confidence=p.pnp_confidence, flags=self._pnp_flag)
        except cv2.error as exc:  # degenerate point sets (e.g. all collinear) raise in OpenCV
            return VisualStep(math.nan, VoStatus.PNP_FAILED, **counts, detail=f"solvePnPRansac: {exc.msg}")
        if not found or inliers is None:
            return VisualStep(math.nan, VoStatus.PNP_FAILED, **counts, detail="solvePnPRansac found no pose")
        n_inliers = len(inliers)
        if n_inliers < p.min_inliers:
            return VisualStep(math.nan, VoStatus.TOO_FEW_INLIERS, inliers=n_inliers, **counts,
                              detail=f"{n_inliers} PnP inliers, need {p.min_inliers}")
        rotation, _ = cv2.Rodrigues(rvec)
        translation = tvec.reshape(3)
        displacement = -rotation.T @ translation
        pose = {"rotation": rotation, "translation_m": translation, "camera_displacement_m": displacement}
        step_m = float(np.linalg.norm(displacement))
        if not math.isfinite(step_m) or step_m > p.max_step_m:
            return VisualStep(math.nan, VoStatus.IMPLAUSIBLE_STEP, inliers=n_inliers, **counts, **pose,
                              detail=f"camera moved {step_m:.3f} m in one frame, limit max_step_m {p.max_step_m}")
        along_m = float(p.forward_axis @ displacement)
        return VisualStep(along_m, VoStatus.OK, inliers=n_inliers, **counts, **pose)

    @staticmethod
    def _finish(t0: float, step: VisualStep) -> VisualStep:
        return replace(step, elapsed_ms=(time.perf_counter() - t0) * 1e3)


def along_track_series(steps: Iterable[VisualStep]) -> np.ndarray:
    """The per-frame forward steps (NaN where failed), as `visual_increments` takes them."""
    return np.array([s.along_track_m for s in steps], dtype=np.float64)
