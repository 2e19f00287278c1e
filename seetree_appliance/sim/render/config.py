"""Renderer settings: intrinsics preset, camera height, depth-noise model and lighting presets.

The D435 intrinsics are the perception module's presets (perception/width/geometry.py); the
depth-noise slope defaults to the observation-level simulator's [camera] value so the two
simulators agree on how depth error grows with range.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from seetree_appliance.errors import DataError
from seetree_appliance.perception.width.geometry import (
    D435_COLOUR_640x480,
    D435_COLOUR_848x480,
    Intrinsics,
)
from seetree_appliance.sim.config import CameraConfig

INTRINSICS_PRESETS: dict[str, Intrinsics] = {"848x480": D435_COLOUR_848x480, "640x480": D435_COLOUR_640x480}


def intrinsics_preset(name: str) -> Intrinsics:
    """The D435 colour intrinsics called `name` ('848x480' or '640x480')."""
    try:
        return INTRINSICS_PRESETS[name]
    except KeyError:
        raise DataError(f"unknown intrinsics preset {name!r}; use one of {', '.join(INTRINSICS_PRESETS)}") from None


@dataclass(frozen=True)
class Lighting:
    """Ambient + directional light. Colours are linear RGB in [0, 1]."""

    name: str
    ambient: float                  # light reaching every surface
    sun: float                      # directional light at normal incidence
    sun_azimuth_rad: float          # map-frame direction the light comes from (CCW from x)
    sun_elevation_rad: float
    shadow_strength: float          # 0: no canopy-shadow bands, 1: bands fully dark
    tint: tuple[float, float, float]
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    haze: tuple[float, float, float]
    haze_distance_m: float          # colour is half `haze` at this range


LIGHTING_PRESETS: dict[str, Lighting] = {
    "sun": Lighting("sun", 0.35, 0.85, np.radians(200.0), np.radians(40.0), 0.65, (1.0, 0.97, 0.9),
                    (0.35, 0.55, 0.9), (0.75, 0.85, 0.95), (0.72, 0.8, 0.88), 30.0),
    "shade": Lighting("shade", 0.42, 0.18, np.radians(200.0), np.radians(40.0), 0.2, (0.9, 0.95, 1.05),
                      (0.45, 0.6, 0.85), (0.7, 0.78, 0.88), (0.6, 0.66, 0.72), 22.0),
    "overcast": Lighting("overcast", 0.75, 0.12, np.radians(200.0), np.radians(70.0), 0.0, (0.97, 0.98, 1.0),
                         (0.7, 0.72, 0.76), (0.85, 0.86, 0.88), (0.8, 0.81, 0.83), 18.0),
}


def lighting_preset(name: str) -> Lighting:
    try:
        return LIGHTING_PRESETS[name]
    except KeyError:
        raise DataError(f"unknown lighting preset {name!r}; use one of {', '.join(LIGHTING_PRESETS)}") from None


@dataclass(frozen=True)
class RenderConfig:
    """What the rendered D435 sees and how its depth fails."""

    intrinsics: Intrinsics = D435_COLOUR_848x480
    lighting: Lighting = field(default_factory=lambda: LIGHTING_PRESETS["sun"])
    camera_height_m: float = 0.6            # optical centre above the ground
    max_range_m: float = 10.0               # depth beyond this is 0 (no data)
    min_range_m: float = 0.2                # D435 minimum z at 848x480
    scene_range_m: float = 12.0             # objects farther than this are not drawn (haze hides them)
    depth_noise_sd_m_per_m2: float = 0.008  # SD of the depth error = this x z^2
    edge_hole_prob: float = 0.6             # chance a pixel at a depth jump has no depth
    edge_jump_m: float = 0.08               # depth jump that counts as an object edge (plus 2 % of z)
    dark_luma: float = 0.07                 # surfaces darker than this lose depth with dark_hole_prob
    dark_hole_prob: float = 0.5
    thin_px: float = 6.0                    # trunks narrower than this (px) lose depth with thin_hole_prob
    thin_hole_prob: float = 0.5
    leaf_hole_prob: float = 0.15            # leaves: small, moving, poorly textured for stereo
    dropout_prob: float = 0.003             # random isolated holes
    reference_row_frac: float = 0.65        # truth x/depth row: middle of the width pipeline's depth band

    def __post_init__(self) -> None:
        checks = {"camera_height_m": (0.05, 5.0), "max_range_m": (0.3, 65.0), "min_range_m": (0.0, 5.0),
                  "scene_range_m": (1.0, 200.0), "depth_noise_sd_m_per_m2": (0.0, 1.0),
                  "reference_row_frac": (0.0, 1.0)}
        for key, (lo, hi) in checks.items():
            value = getattr(self, key)
            if not lo <= value <= hi:
                raise DataError(f"render setting {key} must be in [{lo}, {hi}] (got {value})")
        if self.min_range_m >= self.max_range_m:
            raise DataError(f"render setting min_range_m ({self.min_range_m}) must be below max_range_m "
                            f"({self.max_range_m})")

    @classmethod
    def from_presets(cls, preset: str = "848x480", lighting: str = "sun", camera: CameraConfig | None = None,
                     **overrides) -> RenderConfig:
        """Intrinsics and lighting by name; depth noise from the sim's [camera] section."""
        cam = camera or CameraConfig()
        base = cls(intrinsics=intrinsics_preset(preset), lighting=lighting_preset(lighting),
                   depth_noise_sd_m_per_m2=cam.depth_noise_sd_m_per_m2)
        return replace(base, **overrides)

    @property
    def reference_row_px(self) -> int:
        return min(int(self.reference_row_frac * self.intrinsics.height_px), self.intrinsics.height_px - 1)
