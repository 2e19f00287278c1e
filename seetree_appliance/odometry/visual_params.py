"""Parameters of visual odometry, validated once, and the camera-to-vehicle axis mapping.

Camera frame (OpenCV, librealsense): x right, y down, z forward along the optical axis.
Vehicle frame: forward (direction of travel), left, up, right-handed.

The D435 looks sideways. With the optical axis pointing to the RIGHT of travel:
    camera z = right = −left,  camera y = down = −up,
    camera x = y × z = (−up) × (−left) = up × left = −forward,
so the vehicle's forward direction is the camera's −x axis. Looking LEFT of travel:
    camera z = left, camera y = −up, camera x = (−up) × left = forward,
so forward is the camera's +x axis.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from seetree_appliance.errors import ConfigError

DETECTORS = ("sift", "orb")
PNP_METHODS = ("iterative", "epnp")
SIFT_MATCHERS = ("brute", "flann")
CAMERA_SIDES = ("right", "left")

# Unit vector of the vehicle's forward direction, in camera coordinates, per camera side.
FORWARD_AXIS_IN_CAMERA = {"right": (-1.0, 0.0, 0.0), "left": (1.0, 0.0, 0.0)}

SOURCE = "visual odometry parameters"
SECTION = "odometry.visual"


def forward_axis_for_yaw(mount_yaw_rad: float) -> tuple[float, float, float]:
    """The vehicle's forward unit vector in OpenCV camera coordinates for a level camera whose
    optical axis is yawed `mount_yaw_rad` from the vehicle's x axis.

    Optical axis z = (cos psi, sin psi, 0) in the vehicle frame, image x = z turned -90 deg about
    up = (sin psi, -cos psi, 0), image y = down; so forward (1, 0, 0) is (sin psi, 0, cos psi) in
    the camera. psi = -90 deg (facing right) gives (-1, 0, 0), the default."""
    x, z = math.sin(mount_yaw_rad), math.cos(mount_yaw_rad)
    return ((0.0 if abs(x) < 1e-12 else x), 0.0, (0.0 if abs(z) < 1e-12 else z))


def forward_axis_for_side(camera_side: str) -> tuple[float, float, float]:
    """The vehicle's forward unit vector in camera coordinates for a sideways camera."""
    if camera_side not in FORWARD_AXIS_IN_CAMERA:
        raise ConfigError(SOURCE, f"must be one of {CAMERA_SIDES} (got {camera_side!r})",
                          section=SECTION, key="camera_side")
    return FORWARD_AXIS_IN_CAMERA[camera_side]


@dataclass(frozen=True)
class VisualOdometryParams:
    """One struct for the whole method; defaults are the original's where it had them (§3.1)."""

    detector: str = "sift"  # "sift" (the paper's) or "orb" (faster, Hamming matching)
    image_scale: float = 0.5  # the original resized colour and depth by 0.5 before detection
    sift_max_features: int = 0  # 0: no cap (OpenCV default, as the original)
    # SIFT's contrast threshold (OpenCV's default 0.04). At 0.04, rendered frames at half scale gave
    # SIFT too few keypoints with depth on most frames; 0.01 keeps the fainter bark and leaf blobs.
    sift_contrast_threshold: float = 0.01
    sift_matcher: str = "brute"  # "brute" (exact L2, the original's) or "flann" (KD-tree, approximate, faster)
    orb_max_features: int = 1500
    # One pyramid level: consecutive frames of a sideways camera differ by a few % in scale, and
    # matches across levels (keypoints quantised to 1.2^level px) biased the steps by −1.7 % in tests.
    orb_levels: int = 1
    # FAST corner threshold (OpenCV's default is 20). On rendered row traversals at half scale, 20
    # found corners almost only on the far horizon, where there is no depth; 5 finds them on bark,
    # leaves and grass (docs/visual-odometry.md, "Drift on a rendered row traversal").
    orb_fast_threshold: int = 5
    ratio_test: float = 0.75  # Lowe's ratio, as the original
    depth_median_px: int = 5  # median filter on the previous depth (original: 5x5); 0 disables
    min_depth_m: float = 0.2  # D435 minimum range; nearer readings are noise
    max_depth_m: float = 6.0  # depth error grows with z²: far points add noise, not information
    depth_edge_px: int = 11  # skip keypoints this close to a depth step or hole; 0 disables
    depth_edge_fraction: float = 0.05  # a depth step: a jump between neighbouring pixels above this share of z
    # Mean of the valid depths in this window (after the edge mask), 0 disables. D435 noise grows
    # with z²; noisy depths of the 3-D points shrink the PnP translation (the yaw absorbs it).
    # At most depth_edge_px, so that the window of a valid pixel never reaches across a step.
    depth_mean_px: int = 11
    min_matches: int = 12
    min_valid_depths: int = 8
    min_inliers: int = 10  # the original accepted any non-empty inlier set
    pnp_iterations: int = 1000
    pnp_reprojection_error_px: float = 4.0
    pnp_confidence: float = 0.99
    pnp_method: str = "iterative"  # cv2.solvePnPRansac's default flag, as the original
    max_step_m: float = 0.5  # a larger camera displacement between two frames is a wrong fit
    # The vehicle's forward direction in camera coordinates; default: camera facing right.
    forward_axis_in_camera: tuple[float, float, float] = FORWARD_AXIS_IN_CAMERA["right"]

    def __post_init__(self) -> None:
        self._check_choice("detector", DETECTORS)
        self._check_choice("pnp_method", PNP_METHODS)
        self._check_choice("sift_matcher", SIFT_MATCHERS)
        self._check_real("image_scale", 0.0, 1.0, low_open=True)
        self._check_real("ratio_test", 0.0, 1.0, low_open=True)
        self._check_real("sift_contrast_threshold", 0.0, 1.0, low_open=True)
        self._check_real("min_depth_m", 0.0, math.inf)
        self._check_real("max_depth_m", self.min_depth_m, math.inf, low_open=True)
        self._check_real("depth_edge_fraction", 0.0, math.inf, low_open=True)
        self._check_real("pnp_reprojection_error_px", 0.0, math.inf, low_open=True)
        self._check_real("pnp_confidence", 0.0, 1.0, low_open=True)
        self._check_real("max_step_m", 0.0, math.inf, low_open=True)
        for key, low in (("sift_max_features", 0), ("orb_max_features", 1), ("orb_levels", 1),
                         ("orb_fast_threshold", 1), ("min_matches", 4),
                         ("min_valid_depths", 4), ("min_inliers", 4), ("pnp_iterations", 1)):
            self._check_int(key, low)  # solvePnPRansac needs at least 4 points
        if self.depth_edge_px != 0:
            self._check_int("depth_edge_px", 3)
        if self.depth_mean_px != 0:
            self._check_int("depth_mean_px", 3)
            if self.depth_mean_px % 2 == 0 or self.depth_edge_px == 0 or self.depth_mean_px > self.depth_edge_px:
                self._fail("depth_mean_px", "must be 0 (off) or an odd window no larger than depth_edge_px "
                           f"({self.depth_edge_px}), so it never averages across a silhouette; set it to 0 with "
                           f"depth_edge_px = 0 (got {self.depth_mean_px!r})")
        if self.depth_median_px not in (0, 3, 5):
            # cv2.medianBlur on uint16 supports only apertures 3 and 5.
            self._fail("depth_median_px", f"must be 0 (off), 3 or 5 (got {self.depth_median_px!r})")
        self._check_axis()

    @property
    def forward_axis(self) -> np.ndarray:
        return np.asarray(self.forward_axis_in_camera, dtype=np.float64)

    def _fail(self, key: str, problem: str) -> None:
        raise ConfigError(SOURCE, problem, section=SECTION, key=key)

    def _check_choice(self, key: str, choices: tuple[str, ...]) -> None:
        if getattr(self, key) not in choices:
            self._fail(key, f"must be one of {choices} (got {getattr(self, key)!r})")

    def _check_real(self, key: str, low: float, high: float, low_open: bool = False) -> None:
        value = getattr(self, key)
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
        ok = ok and (value > low if low_open else value >= low) and value <= high
        if not ok:
            bracket = "(" if low_open else "["
            self._fail(key, f"must be a finite number in {bracket}{low}, {high}] (got {value!r})")

    def _check_int(self, key: str, low: int) -> None:
        value = getattr(self, key)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
            self._fail(key, f"must be a whole number >= {low} (got {value!r})")

    def _check_axis(self) -> None:
        axis = np.asarray(self.forward_axis_in_camera, dtype=np.float64)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or abs(np.linalg.norm(axis) - 1.0) > 1e-6:
            self._fail("forward_axis_in_camera", "must be a unit 3-vector in camera coordinates, "
                       f"e.g. {FORWARD_AXIS_IN_CAMERA['right']} for a camera facing right of travel "
                       f"(got {self.forward_axis_in_camera!r})")
