"""Simulator configuration: one frozen dataclass per TOML section, units in every field name.

These are the *true* noise parameters of the simulated world and sensors. The particle
filter's assumed noise lives in its own parameters (localization/), never here.

`SimConfig.default()` holds the only copy of the defaults; `default_toml_text()` renders it
with each field's meaning; `load_sim_config(path)` overrides any subset of it from a TOML
file and rejects unknown sections/keys, wrong types and out-of-range values with a
`ConfigError` naming the section and key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError


def _f(default, doc: str, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False):
    """A config field: default, meaning (with units) and inclusive bounds (lo may be open)."""
    return tomlschema.key(default, doc=doc, lo=lo, hi=hi, lo_open=lo_open)


@dataclass(frozen=True)
class WorldConfig:
    """The truth behind the map."""

    mapping_error_sd_m: float = _f(0.03, "SD per axis of the true trunk position about its mapped position (m)", 0.0, 1.0)
    headland_clearance_m: float = _f(2.0, "distance past an alley's last trunk where traversals start/end and turns begin (m)", 0.5, 20.0)


@dataclass(frozen=True)
class TrajectoryConfig:
    """How the vehicle is driven."""

    rate_hz: float = _f(50.0, "ground-truth sample rate (Hz)", 50.0, 1000.0)
    speed_mps: float = _f(0.4, "nominal in-row speed (m/s)", 0.05, 5.0)
    turn_speed_mps: float = _f(0.3, "nominal speed in headland turns (m/s)", 0.05, 5.0)
    speed_transition_m: float = _f(1.5, "path length over which the speed changes entering/leaving a turn (m)", 0.0, 20.0)
    speed_variation_sd_frac: float = _f(0.05, "SD of the smooth relative speed variation (fraction of nominal)", 0.0, 0.5)
    speed_correlation_m: float = _f(5.0, "correlation length of the speed variation (Gaussian kernel SD, m of path)", 0.1, 100.0, lo_open=True)
    lateral_offset_sd_m: float = _f(0.07, "SD of the slow lateral offset from the alley centre line (m)", 0.0, 1.0)
    lateral_offset_correlation_m: float = _f(8.0, "correlation length of the slow lateral offset (m of path)", 0.1, 200.0)
    heading_wobble_sd_deg: float = _f(2.0, "SD of the fast heading wobble about the path (deg)", 0.0, 20.0)
    heading_wobble_correlation_m: float = _f(1.0, "correlation length of the heading wobble (m of path)", 0.1, 50.0)
    lateral_offset_max_m: float = _f(0.2, "soft limit of the total lateral offset (m)", 0.01, 1.0)
    min_turn_radius_m: float = _f(1.2, "tightest turn radius the vehicle drives; narrower alleys get a loop turn (m)", 0.3, 20.0)
    curvature_smoothing_m: float = _f(0.6, "length of the curvature ramps into/out of arcs (m); 0 = heading-continuous only", 0.0, 5.0)
    path_step_m: float = _f(0.01, "arc-length resolution of the internal path (m)", 0.001, 0.1)


@dataclass(frozen=True)
class WheelConfig:
    """Wheel odometry (forward speed and yaw rate) of a skid-steer vehicle."""

    rate_hz: float = _f(50.0, "output rate (Hz)", 1.0, 1000.0)
    speed_scale_error_sd_frac: float = _f(0.02, "SD of the per-run speed scale error (wheel radius; fraction)", 0.0, 0.5)
    speed_noise_sd_mps: float = _f(0.01, "SD of white noise on the reported speed (m/s)", 0.0, 1.0)
    slip_rate_per_s: float = _f(0.01, "rate of reduced-traction bursts (Poisson, 1/s)", 0.0, 10.0)
    slip_duration_s: float = _f(2.0, "duration of one slip burst (s)", 0.0, 60.0)
    slip_speed_excess_frac: float = _f(0.25, "wheel speed above true speed during a burst (fraction)", 0.0, 5.0)
    yaw_rate_noise_sd_rps: float = _f(0.01, "SD of white noise on the reported yaw rate (rad/s)", 0.0, 1.0)
    yaw_rate_bias_sd_rps: float = _f(0.0003, "SD of the per-run constant yaw-rate bias (rad/s)", 0.0, 0.1)
    yaw_rate_scale_error_sd_frac: float = _f(0.01, "SD of the per-run yaw-rate scale error when driving straight (fraction)", 0.0, 0.5)
    skid_yaw_rate_scale_error_mean_frac: float = _f(0.03, "mean extra yaw-rate over-report in turns from skid steering (fraction)", -0.5, 0.5)
    skid_yaw_rate_scale_error_sd_frac: float = _f(0.02, "SD across runs of that extra turn scale error (fraction)", 0.0, 0.5)
    skid_full_yaw_rate_rps: float = _f(0.15, "yaw rate at which the skid error reaches its full size (rad/s)", 0.001, 10.0)


@dataclass(frozen=True)
class ImuConfig:
    """BNO085-like orientation output: yaw in the map frame."""

    rate_hz: float = _f(100.0, "output rate (Hz)", 1.0, 1000.0)
    yaw_bias_sd_deg: float = _f(2.0, "SD of the per-run constant yaw offset (heading reference error, deg)", 0.0, 45.0)
    yaw_random_walk_sd_deg_per_sqrt_s: float = _f(0.03, "yaw random-walk drift (deg per sqrt(s))", 0.0, 10.0)
    yaw_noise_sd_deg: float = _f(0.5, "SD of white noise on each yaw sample (deg)", 0.0, 20.0)


@dataclass(frozen=True)
class GnssConfig:
    """Uncorrected single-antenna fix (no RTK/NTRIP)."""

    rate_hz: float = _f(10.0, "fix rate (Hz)", 1.0, 20.0)
    offset_sd_m: float = _f(0.4, "stationary SD per axis of the slowly drifting position offset (m)", 0.0, 20.0)
    offset_correlation_time_s: float = _f(120.0, "time constant of the mean-reverting offset (s)", 1.0, 1.0e5)
    noise_sd_m: float = _f(0.02, "SD per axis of white noise on each fix (m)", 0.0, 5.0)
    # The receiver's own velocity (Doppler; RMC/VTG speed and course) does not carry the position
    # offset above: code multipath and the slow atmospheric delays hardly change the carrier's rate.
    velocity_noise_sd_mps: float = _f(0.05, "SD per axis of white noise on each epoch's velocity "
                                      "(m/s; the ZED-F9P datasheet's velocity accuracy)", 0.0, 5.0)
    velocity_bias_sd_mps: float = _f(0.005, "stationary SD per axis of the slowly varying velocity "
                                     "error (m/s; an assumption: docs/simulator.md)", 0.0, 5.0)
    velocity_bias_correlation_time_s: float = _f(60.0, "time constant of the slowly varying velocity "
                                                 "error (s)", 0.1, 1.0e5)
    antenna_x_m: float = _f(0.0, "antenna position on the vehicle, forward of the vehicle origin (m)", -5.0, 5.0)
    antenna_y_m: float = _f(0.0, "antenna position on the vehicle, left of the vehicle origin (m)", -5.0, 5.0)
    hdop: float = _f(0.9, "reported horizontal dilution of precision", 0.1, 50.0)
    satellites: int = _f(14, "reported number of satellites used", 0, 64)


@dataclass(frozen=True)
class VisualOdometryConfig:
    """Frame-to-frame forward displacement (SIFT + PnP keeping only the x component)."""

    scale_error_sd_frac: float = _f(0.01, "SD of the per-run scale error (depth scale; fraction)", 0.0, 0.5)
    relative_noise_sd_frac: float = _f(0.05, "SD of per-frame noise proportional to the displacement (fraction)", 0.0, 2.0)
    absolute_noise_sd_m: float = _f(0.002, "SD of per-frame additive noise (m)", 0.0, 1.0)
    turn_noise_sd_m_per_rad: float = _f(0.2, "SD of extra per-frame noise per radian turned between frames (m/rad)", 0.0, 10.0)
    failure_prob: float = _f(0.02, "probability that a frame gives no estimate (NaN)", 0.0, 1.0)
    turn_failure_prob: float = _f(0.15, "extra failure probability at full turn rate", 0.0, 1.0)
    turn_full_yaw_rate_rps: float = _f(0.2, "yaw rate at which the turn terms reach their full size (rad/s)", 0.001, 10.0)


@dataclass(frozen=True)
class CameraConfig:
    """RGB-D camera facing right of travel, and the trunk detector behind it."""

    fps: float = _f(10.0, "frame rate (frames/s)", 0.5, 90.0)
    image_width_px: int = _f(640, "image width (px)", 16, 8192)
    image_height_px: int = _f(480, "image height (px)", 16, 8192)
    hfov_deg: float = _f(55.0, "horizontal field of view (deg; D435 colour 69.4 at 848x480)", 5.0, 170.0)
    mount_x_m: float = _f(0.0, "camera position forward of the vehicle origin (m)", -5.0, 5.0)
    mount_y_m: float = _f(-0.3, "camera position left of the vehicle origin (m; negative = right)", -5.0, 5.0)
    mount_yaw_deg: float = _f(-90.0, "optical-axis yaw relative to the vehicle x axis (deg; -90 = facing right)", -180.0, 180.0)
    min_depth_m: float = _f(0.3, "nearest measurable depth along the optical axis (m)", 0.0, 10.0)
    max_depth_m: float = _f(2.0, "depth cut-off along the optical axis (m)", 0.1, 20.0)
    edge_zone_frac: float = _f(0.05, "width of the edge zone on each side of the image (fraction of width)", 0.0, 0.45)
    edge_max_mask_frac: float = _f(0.1, "drop a trunk with more than this fraction of its mask in the edge zones", 0.0, 1.0)
    detection_prob: float = _f(0.9, "probability that a visible trunk/post is detected", 0.0, 1.0)
    random_occlusion_prob: float = _f(0.05, "probability that leaves/grass hide a visible trunk in a frame", 0.0, 1.0)
    occlusion_max_covered_frac: float = _f(0.5, "a trunk is occluded when nearer trunks cover more than this fraction of it", 0.0, 1.0)
    depth_noise_sd_m_per_m2: float = _f(0.008, "depth noise SD per squared metre of depth (m/m^2; D435-like z^2 growth)", 0.0, 1.0)
    depth_bias_m: float = _f(-0.01, "depth bias (m; negative = the trunk's front surface rather than its centre)", -0.5, 0.5)
    bearing_noise_sd_rad: float = _f(0.003, "SD of the bearing (image x) noise (rad)", 0.0, 0.5)
    post_misclass_prob: float = _f(0.02, "probability that a post is reported as a tree (class 0)", 0.0, 1.0)
    tree_misclass_prob: float = _f(0.005, "probability that a tree is reported as a post (class 1)", 0.0, 1.0)
    false_positive_rate_per_frame: float = _f(0.05, "mean number of false detections per frame (Poisson)", 0.0, 20.0)
    false_positive_post_prob: float = _f(0.2, "fraction of false detections reported as posts", 0.0, 1.0)
    false_positive_width_mean_m: float = _f(0.07, "mean width of false detections (m)", 0.005, 1.0)
    false_positive_width_sd_m: float = _f(0.02, "SD of the width of false detections (m)", 0.0, 1.0)


@dataclass(frozen=True)
class WidthErrorConfig:
    """Width-estimate error, fitted to data/orchard_measurements (`seetree sim fit-widths`).

    error = intercept + image_edge_error * |x - W/2| / (W/2) + tree bias + frame noise; the tree
    bias is Gaussian (partly persistent across runs) plus, for a few trees, a gross error; the
    frame noise is Gaussian with occasional glitches.
    """

    intercept_m: float = _f(0.00015, "error of a trunk at the image centre (m) [fitted]", -0.1, 0.1)
    image_edge_error_m: float = _f(0.00895, "extra error at the image edge, linear in |x - W/2| (m) [fitted]", -0.1, 0.1)
    tree_bias_sd_m: float = _f(0.00355, "SD of the per-tree bias (m) [fitted]", 0.0, 0.1)
    tree_bias_persistent_frac: float = _f(0.64, "fraction of the tree-bias variance kept across runs of one world [fitted]", 0.0, 1.0)
    tree_gross_error_prob: float = _f(0.011, "probability that a tree has a gross persistent error (e.g. a stake in its mask) [fitted]", 0.0, 1.0)
    tree_gross_error_mean_m: float = _f(0.03477, "mean of that gross error (m) [fitted]", -0.5, 0.5)
    frame_noise_sd_m: float = _f(0.00218, "SD of the per-frame width noise (m) [fitted]", 0.0, 0.1)
    frame_glitch_prob: float = _f(0.0217, "probability of a per-frame glitch (partial/merged mask) [fitted]", 0.0, 1.0)
    frame_glitch_sd_m: float = _f(0.01901, "SD of the width error of a glitch frame (m) [fitted]", 0.0, 0.5)
    min_width_m: float = _f(0.005, "smallest width reported (m)", 0.0, 0.1)


@dataclass(frozen=True)
class SimConfig:
    """All simulator sections."""

    world: WorldConfig = field(default_factory=WorldConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    wheel: WheelConfig = field(default_factory=WheelConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    visual_odometry: VisualOdometryConfig = field(default_factory=VisualOdometryConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    widths: WidthErrorConfig = field(default_factory=WidthErrorConfig)

    @classmethod
    def default(cls) -> "SimConfig":
        return cls()

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return dataclasses.asdict(self)


SECTIONS: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(SimConfig)}  # type: ignore[misc]


class _Messages(tomlschema.Messages):
    """The simulator's wording of config errors (terser than the appliance's)."""

    def key_outside_section(self, path, name, sections):
        return self.unknown_section(path, name, sections)

    def unknown_section(self, path, name, sections):
        return ConfigError(path, f"unknown section (known: {', '.join(sections)})", section=name)

    def not_a_table(self, path, name, table):
        return ConfigError(path, "must be a table of keys", section=name)

    def unknown_key(self, path, section, key, keys):
        return ConfigError(path, f"unknown key (known: {', '.join(keys)})", section=section, key=key)

    def wrong_type(self, spec, raw):
        return f"expected {spec.type}, got {raw!r}"

    not_finite = wrong_type

    def not_allowed(self, spec, value, bound):
        if bound == "lo":
            return f"must be {'>' if spec.lo_open else '>='} {spec.lo} (got {value!r})"
        if bound == "hi":
            return f"must be <= {spec.hi} (got {value!r})"
        return super().not_allowed(spec, value, bound)  # pragma: no cover - no choices here


_SCHEMA = tomlschema.Schema(SimConfig, SECTIONS, _Messages())


def _cross_checks(source: str, cfg: SimConfig) -> None:
    cam = cfg.camera
    if cam.min_depth_m >= cam.max_depth_m:
        raise ConfigError(source, f"must be below max_depth_m ({cam.max_depth_m})", section="camera", key="min_depth_m")
    if cfg.widths.frame_noise_sd_m < 0:  # pragma: no cover - bounds already reject it
        raise ConfigError(source, "must be >= 0", section="widths", key="frame_noise_sd_m")


def sim_config_from_dict(data: Mapping[str, Any], source: str = "<dict>",
                         base: SimConfig | None = None) -> SimConfig:
    """Override `base` (default: the defaults) with the sections/keys present in `data`."""
    cfg = _SCHEMA.from_mapping(data, source, base if base is not None else SimConfig.default())
    _cross_checks(source, cfg)
    return cfg


def parse_sim_config(text: str, source: str = "<string>") -> SimConfig:
    """A SimConfig from TOML text that overrides any subset of the defaults."""
    return sim_config_from_dict(tomlschema.parse_toml(text, source, "not valid TOML"), source)


def load_sim_config(path: str | Path) -> SimConfig:
    """Read a simulator TOML file (any subset of sections/keys) over the defaults."""
    return parse_sim_config(tomlschema.read_toml_file(path, "cannot be read"), str(Path(path)))


def _toml_value(value: Any) -> str:
    if not isinstance(value, (bool, int, float)):
        raise TypeError(f"cannot render {value!r}")  # pragma: no cover
    return tomlschema.format_value(value, ndigits=None)


def config_toml_text(cfg: SimConfig, header: str = "") -> str:
    """Render every section and key of `cfg` as TOML, with each field's meaning as a comment."""
    return _SCHEMA.render(cfg, header=header, comments="above", ndigits=None)


DEFAULT_HEADER = """SeeTree simulator defaults (`seetree sim defaults`).
The simulator's TRUE world and sensor noise; the filter's assumed noise is configured
separately. Copy any subset of sections/keys into a file and pass it with --sim-config;
unknown sections or keys are rejected. Units are in every key name: _m metres, _s seconds,
_mps m/s, _rps rad/s, _deg degrees, _rad radians, _hz Hz, _px pixels, _frac fractions,
_prob probabilities. [fitted] = fitted to data/orchard_measurements (`seetree sim fit-widths`)."""


def default_toml_text() -> str:
    """The full default configuration as commented TOML."""
    return config_toml_text(SimConfig.default(), DEFAULT_HEADER)
