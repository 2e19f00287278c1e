"""Pinhole camera intrinsics and the geometry that turns mask pixels into metres.

Pixel convention here is the intrinsics' (OpenCV, librealsense): the centre of column u is at
u, so column u covers [u − 0.5, u + 0.5). Detection boxes and the pipeline's reported x_px use
the continuous convention instead (column u covers [u, u + 1)); `optical_u` converts.

Camera frame: x right, y down, z forward along the optical axis (metres). The depth image of
a RealSense is z (not range), aligned to colour, so the colour intrinsics apply to it.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from seetree_appliance.errors import ConfigError


@dataclass(frozen=True)
class Intrinsics:
    """One colour stream's pinhole model (no distortion: the D435 colour stream reports
    Brown-Conrady with zero coefficients) and the depth image's unit."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float  # principal point, OpenCV convention (pixel centres at integers)
    cy_px: float
    depth_scale_m_per_unit: float = 0.001  # D435 default depth unit: 1 mm
    source: str = "camera intrinsics"

    def __post_init__(self) -> None:
        for key in ("width_px", "height_px"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                self._fail(key, f"must be a whole number of pixels >= 1 (got {value!r})")
        for key in ("fx_px", "fy_px", "depth_scale_m_per_unit"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
                self._fail(key, f"must be a finite number > 0 (got {value!r})")
        for key, size in (("cx_px", self.width_px), ("cy_px", self.height_px)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not -0.5 <= value <= size - 0.5:
                self._fail(key, f"must lie in the image, -0.5 to {size - 0.5} px (got {value!r})")

    def _fail(self, key: str, problem: str) -> None:
        raise ConfigError(self.source, problem + ". Take the values from the camera's camera_info or "
                          "rs2 intrinsics for this stream", section="camera.intrinsics", key=key)

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view, for comparison with the original's HFOV setting."""
        left = math.atan((self.cx_px + 0.5) / self.fx_px)
        right = math.atan((self.width_px - 0.5 - self.cx_px) / self.fx_px)
        return math.degrees(left + right)

    def scaled(self, factor: float) -> Intrinsics:
        """The same camera on an image resized by `factor` (e.g. 0.5 for half-size frames)."""
        return Intrinsics(round(self.width_px * factor), round(self.height_px * factor), self.fx_px * factor,
                          self.fy_px * factor, (self.cx_px + 0.5) * factor - 0.5, (self.cy_px + 0.5) * factor - 0.5,
                          self.depth_scale_m_per_unit, self.source)


# D435 colour stream. 848x480: the unit hard-coded in the original's visual odometry
# (REFERENCE.md §2.4; cx ≈ 424 shows it is the 848-wide stream). 640x480 is the central 4:3
# crop of the same sensor mode at the same scale (both have 480 rows of the 1080-row sensor),
# so fx, fy, cy carry over and cx moves by (848 − 640)/2 = 104 px. That gives HFOV 55.5° at
# 640x480, close to the original's 55° setting (fx 614.7). Units differ by ~1% (published
# 640x480 values are fx ≈ 605-617): read the real values from camera_info / rs2_intrinsics.
D435_COLOUR_848x480 = Intrinsics(848, 480, 608.389, 607.683, 428.622, 246.877, 0.001, "D435 preset 848x480")
D435_COLOUR_640x480 = Intrinsics(640, 480, 608.389, 607.683, 324.622, 246.877, 0.001, "D435 preset 640x480")
D435_COLOUR_PRESETS = {(848, 480): D435_COLOUR_848x480, (640, 480): D435_COLOUR_640x480}


def preset_for(width_px: int, height_px: int) -> Intrinsics | None:
    """The D435 colour preset for a frame size, or None."""
    return D435_COLOUR_PRESETS.get((width_px, height_px))


def optical_u(u_continuous_px: np.ndarray | float) -> np.ndarray | float:
    """Continuous pixel coordinate (column u covers [u, u+1)) -> intrinsics convention."""
    return u_continuous_px - 0.5


def ray_angle_rad(u_optical_px: np.ndarray | float, intr: Intrinsics) -> np.ndarray | float:
    """Horizontal angle of the ray through image column u (optical convention); + is right."""
    return np.arctan((np.asarray(u_optical_px, dtype=np.float64) - intr.cx_px) / intr.fx_px)


def cylinder_diameter_m(half_angle_rad: np.ndarray, surface_range_m: np.ndarray | float,
                        axis_offset_radii: float) -> np.ndarray:
    """Diameter of a vertical cylinder whose silhouette spans 2·half_angle, seen at a horizontal
    range `surface_range_m` to its measured surface.

    The silhouette rays are tangent to the circle, so r = ρ·sin(α) with ρ the range to the
    axis. The axis lies `axis_offset_radii`·r behind the measured surface: ρ = ρs + k·r, which
    gives r = ρs·sin α / (1 − k·sin α). With k = 0 this is 2·ρs·sin α, which is z·Δu/fx for a
    small object on the optical axis. Unlike a uniform m/px scale it does not stretch objects
    off the image centre (by 1/cos of their angle: 13% at the edge of a 55° image).
    """
    s = np.sin(np.asarray(half_angle_rad, dtype=np.float64))
    return 2.0 * np.asarray(surface_range_m) * s / (1.0 - axis_offset_radii * s)


def axis_offset_radii_for_percentile(percentile: float) -> float:
    """How many radii the trunk axis lies behind the depth percentile of its visible surface.

    A cylinder's visible half, sampled by image columns (uniform in lateral offset x = r sin φ),
    has depth r(1 − cos φ) behind its front. The fraction p of pixels within depth d of the
    front is sqrt(1 − (1 − d/r)²), so the p-th percentile lies r·(1 − sqrt(1 − p²)) behind the
    front and r·sqrt(1 − p²) in front of the axis (0.76 r at the original's 65th percentile).
    """
    p = min(max(percentile / 100.0, 0.0), 1.0)
    return math.sqrt(1.0 - p * p)


def camera_point_m(angle_rad: float, range_m: float) -> tuple[float, float]:
    """(x right, z forward) of a point at a horizontal angle and horizontal range."""
    return range_m * math.sin(angle_rad), range_m * math.cos(angle_rad)


def camera_to_vehicle(x_right_m, z_m, mount_x_m: float, mount_y_m: float, mount_yaw_rad: float) -> np.ndarray:
    """(n, 2) vehicle-frame positions (x forward, y left) of camera-frame points (x right, z along
    the optical axis) for a level camera at (mount_x_m, mount_y_m) whose optical axis is yawed
    `mount_yaw_rad` from the vehicle's x axis (-pi/2 = facing right)."""
    ax, ay = math.cos(mount_yaw_rad), math.sin(mount_yaw_rad)  # optical axis in the vehicle frame
    rx, ry = math.sin(mount_yaw_rad), -math.cos(mount_yaw_rad)  # image right in the vehicle frame
    x_right_m, z_m = np.asarray(x_right_m, float), np.asarray(z_m, float)
    return np.column_stack([mount_x_m + z_m * ax + x_right_m * rx,
                            mount_y_m + z_m * ay + x_right_m * ry]).reshape(-1, 2)
