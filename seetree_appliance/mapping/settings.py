"""[mapping] The map builder's settings, and the lever arms it takes from [gnss] and [camera].

The antenna-to-camera offset is not a [mapping] key: it is `camera.lever_arm_*` minus
`gnss.antenna_*`, the keys docs/calibration.md has the installer measure. The builder insists
that the config file *states* the four horizontal ones: their defaults describe no vehicle in
particular, and a lever arm left at its default puts every trunk off by its error (metres),
silently. The heights (`*_z_m`) may stay at their defaults; they only matter on slopes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError

_key = tomlschema.key

# (section, key) the builder needs stated in the config file.
LEVER_ARM_KEYS = (("gnss", "antenna_x_m"), ("gnss", "antenna_y_m"),
                  ("camera", "lever_arm_x_m"), ("camera", "lever_arm_y_m"))


@dataclass(frozen=True)
class MappingSettings:
    """[mapping] Building and updating the orchard map from a drive (docs/mapping.md)."""

    accept_rtk_float: bool = _key(True, doc="use RTK float fixes (GGA quality 5) as well as RTK fixed (4)")
    max_fix_gap_s: float = _key(0.5, unit="s", lo=0.05, hi=10.0,
                                doc="a frame needs an RTK fix this close before and after it, else it is skipped")
    frame_stride: int = _key(1, lo=1, hi=100, doc="use every n-th recorded frame")
    min_score: float = _key(0.3, lo=0.0, hi=1.0,
                            doc="segmentation score a detection needs (replaces [width_pipeline] "
                                "segmentation_min_score: the shipped model scores posts about 0.4)")
    align_heading: bool = _key(True, doc="estimate the IMU's heading offset against the RTK track "
                                         "(the course while driving straight)")
    heading_window_s: float = _key(60.0, unit="s", lo=5.0, hi=3600.0,
                                   doc="the heading offset is a running median over this window")
    imu_smoothing_s: float = _key(0.2, unit="s", lo=0.0, hi=2.0,
                                  doc="the IMU heading at a frame is the mean over this window")
    cluster_radius_m: float = _key(0.15, unit="m", lo=0.02, hi=1.0,
                                   doc="kernel radius of the mean shift that groups detections into trunks")
    gate_m: float = _key(0.3, unit="m", lo=0.05, hi=2.0,
                         doc="a detection farther than this from its trunk's position is left out")
    min_observations: int = _key(2, lo=1, hi=100,
                                 doc="trunks seen fewer times are dropped (a single detection is mostly noise)")
    review_min_observations: int = _key(4, lo=1, hi=1000, doc="flag trunks seen fewer times for review")
    review_position_sd_m: float = _key(0.06, unit="m", lo=0.0, lo_open=True, hi=1.0,
                                       doc="flag trunks whose detections spread more (SD per axis)")
    review_width_sd_m: float = _key(0.012, unit="m", lo=0.0, lo_open=True, hi=0.5,
                                    doc="flag trunks whose widths spread more (SD)")
    post_vote_frac: float = _key(0.5, lo=0.0, lo_open=True, hi=1.0,
                                 doc="a trunk is a post when this share of its detections (score-weighted) say post")
    width_bias_m: float = _key(0.0, unit="m", lo=-0.05, hi=0.05,
                               doc="known mean error of the width pipeline, subtracted from every fused width")
    row_gap_m: float = _key(1.0, unit="m", lo=0.1, hi=20.0,
                            doc="an across-row gap wider than this separates two rows")
    first_row_number: int = _key(1, lo=-1_000_000, hi=1_000_000, doc="number of the first row of a built map")
    coverage_min_frames: int = _key(2, lo=1, hi=1000,
                                    doc="an object counts as driven past when it was this many frames inside "
                                        "the camera's usable view")
    match_radius_m: float = _key(0.3, unit="m", lo=0.02, hi=5.0,
                                 doc="map update: a trunk this close to a mapped object is that object")
    width_change_m: float = _key(0.005, unit="m", lo=0.0, hi=0.5,
                                 doc="map update: a width change larger than this is reported")
    position_change_m: float = _key(0.1, unit="m", lo=0.0, hi=5.0,
                                    doc="map update: a position shift larger than this is reported")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<dict>") -> "MappingSettings":
        from seetree_appliance.outputs import settings_from_mapping

        return settings_from_mapping(cls, "mapping", data, source)

    def check(self, source: str) -> None:
        if self.review_min_observations < self.min_observations:
            raise ConfigError(source, f"must be at least min_observations ({self.min_observations}; got "
                              f"{self.review_min_observations})", section="mapping", key="review_min_observations")
        if self.gate_m < self.cluster_radius_m:
            raise ConfigError(source, f"must be at least cluster_radius_m ({self.cluster_radius_m:g} m; got "
                              f"{self.gate_m:g} m)", section="mapping", key="gate_m")


@dataclass(frozen=True)
class Rig:
    """Where the antenna and the camera sit on the vehicle (vehicle frame: x forward, y left, z up)."""

    antenna_xyz_m: tuple[float, float, float]
    camera_xyz_m: tuple[float, float, float]
    camera_yaw_rad: float  # optical axis from vehicle x, CCW (-pi/2 = facing right)

    @property
    def antenna_to_camera_m(self) -> tuple[float, float, float]:
        return tuple(c - a for c, a in zip(self.camera_xyz_m, self.antenna_xyz_m))  # type: ignore[return-value]


@dataclass(frozen=True)
class MappingConfig:
    """What the builder takes from one appliance config file."""

    source: str  # the file (or "the recording's config") named in errors
    settings: MappingSettings
    rig: Rig
    app: Any  # the whole config.AppConfig ([perception] model, [width_pipeline])


def mapping_config(text: str, source: str) -> MappingConfig:
    """Parse an appliance config's TOML text for mapping; ConfigError on a bad file or an unstated lever arm."""
    from seetree_appliance.config import loads_config

    raw = tomlschema.parse_toml(text, source, "is not valid TOML")
    missing = [f"{section}.{key}" for section, key in LEVER_ARM_KEYS
               if not isinstance(raw.get(section), dict) or key not in raw[section]]
    if missing:
        raise ConfigError(source, f"the lever arm is not stated: {', '.join(missing)} "
                          f"{'is' if len(missing) == 1 else 'are'} missing. Mapping places every trunk from the "
                          "GNSS antenna through the camera, so measure the antenna's and the camera's position on "
                          "the vehicle (docs/calibration.md) and write them into the file; `seetree calibrate check "
                          f"{source}` lists what is still at its default", section=missing[0].split(".")[0],
                          key=missing[0].split(".")[1])
    app = loads_config(text, source)
    settings = app.mapping
    settings.check(source)
    cam, gnss = app.camera, app.gnss
    rig = Rig((gnss.antenna_x_m, gnss.antenna_y_m, gnss.antenna_z_m),
              (cam.lever_arm_x_m, cam.lever_arm_y_m, cam.lever_arm_z_m), math.radians(cam.yaw_deg))
    return MappingConfig(source, settings, rig, app)
