"""The filter's own assumed noise and settings: one frozen dataclass per component, units in names.

These are the filter's assumptions, kept apart from the simulator's true noise
(`seetree_appliance.sim.config`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any


@dataclass(frozen=True)
class StartArea:
    """A rotated rectangle of start positions with a heading window.

    The rectangle is `width_m` along its own x axis and `height_m` along its y axis before a
    counter-clockwise rotation of `rotation_rad` about the centre. Headings are drawn within
    `heading_centre_rad` +/- `heading_range_rad`/2, and from the opposite direction too when
    `both_directions` is set.
    """

    centre_x_m: float
    centre_y_m: float
    width_m: float
    height_m: float
    rotation_rad: float = 0.0
    heading_centre_rad: float = 0.0
    heading_range_rad: float = math.radians(10.0)
    both_directions: bool = True

    @property
    def area_m2(self) -> float:
        return self.width_m * self.height_m


@dataclass(frozen=True)
class MotionNoise:
    """Per-step noise on odometry increments (distance d and heading change dtheta).

    sd_d = distance_sd_frac*|d| + distance_sd_m_per_sqrt_s*sqrt(dt)
    sd_theta = heading_sd_frac*|dtheta| + heading_sd_rad_per_m*|d| + heading_sd_rad_per_sqrt_s*sqrt(dt)

    Once the filter has converged (since its last initialisation) it tracks rather than
    searches, and the two heading terms become `tracking_heading_sd_rad_per_m` and
    `tracking_heading_sd_rad_per_sqrt_s` where those are set (None: the same as searching).
    """

    distance_sd_frac: float = 0.05
    distance_sd_m_per_sqrt_s: float = 0.01
    heading_sd_frac: float = 0.05
    heading_sd_rad_per_m: float = 0.02
    heading_sd_rad_per_sqrt_s: float = 0.005
    tracking_heading_sd_rad_per_m: float | None = None
    tracking_heading_sd_rad_per_sqrt_s: float | None = None


# Defaults per odometry source: wheel yaw is the least trustworthy (skid steer), the IMU's
# heading change the most (heading_sd_frac). While searching, the per-metre and per-sqrt(s)
# heading terms are plain wheel's in the IMU-heading modes too: not because the IMU drifts that
# much, but because a cloud that keeps diffusing keeps the true pose represented near an alias's
# tight cluster (the 900 m2 depletion failures). Once converged they drop to what the IMU's
# heading change needs: a tracked cloud whose headings wander crabs sideways through a blind
# headland turn and off the trunks of the lead-out (docs/localization.md has the trials).
DEFAULT_MOTION_NOISE = {
    "wheel": MotionNoise(distance_sd_frac=0.05, heading_sd_frac=0.15, heading_sd_rad_per_m=0.03,
                         heading_sd_rad_per_sqrt_s=0.01),
    "wheel_imu": MotionNoise(distance_sd_frac=0.05, heading_sd_frac=0.03, heading_sd_rad_per_m=0.03,
                             heading_sd_rad_per_sqrt_s=0.01, tracking_heading_sd_rad_per_m=0.01,
                             tracking_heading_sd_rad_per_sqrt_s=0.005),
    "gnss": MotionNoise(distance_sd_frac=0.08, distance_sd_m_per_sqrt_s=0.02, heading_sd_frac=0.03,
                        heading_sd_rad_per_m=0.03, heading_sd_rad_per_sqrt_s=0.01,
                        tracking_heading_sd_rad_per_m=0.01, tracking_heading_sd_rad_per_sqrt_s=0.005),
    "visual": MotionNoise(distance_sd_frac=0.06, distance_sd_m_per_sqrt_s=0.015, heading_sd_frac=0.03,
                          heading_sd_rad_per_m=0.01),
}


@dataclass(frozen=True)
class TrunkLikelihood:
    """Range/bearing/width likelihood of one trunk detection against the nearest mapped object."""

    range_sd_m: float = 0.15
    bearing_sd_rad: float = 0.10
    width_sd_m: float = 0.012
    include_width: bool = True
    # Log-likelihood floor per detection: a false detection costs any particle at most this.
    floor_log: float = -6.0
    # Floor of the width term alone. A trunk whose width the detector gets badly wrong stays
    # wrong in every frame it is seen (~25 frames), so its cost must stay bounded per frame;
    # -1.5 tempered over those frames is about the log-probability of such a trunk (~1 %).
    width_floor_log: float = -1.5
    # Added when a detection's class (tree/post) differs from the mapped object's kind.
    class_mismatch_log: float = -2.0
    # Exponent on each frame's trunk likelihood. A trunk stays in view for ~30 frames and its
    # width and mapping errors persist across them; counting every frame as independent
    # evidence makes the filter overconfident and it collapses onto aliases.
    frame_tempering: float = 0.15
    # Negative evidence: a mapped trunk in view with no detection costs log(1 - detection_prob).
    negative_evidence: bool = True
    detection_prob: float = 0.75


@dataclass(frozen=True)
class CameraView:
    """Where the camera sits on the vehicle and what it can see: for negative evidence.

    A mapped trunk that lies well inside this view but matches no detection lowers a
    particle's weight by log(1 - detection_prob). The view is shrunk by the margins so that
    trunks at the image edge (which the detector's edge filter drops) do not count. The
    candidates come from a precomputed table (localization/view_table.py).
    """

    mount_x_m: float = 0.0
    mount_y_m: float = -0.3
    mount_yaw_rad: float = -math.pi / 2
    hfov_rad: float = math.radians(55.0)
    min_depth_m: float = 0.3
    max_depth_m: float = 2.0
    bearing_margin_rad: float = math.radians(6.0)
    depth_margin_m: float = 0.15


@dataclass(frozen=True)
class OrientationLikelihood:
    """IMU heading likelihood: the paper's lenient sigma beyond a bias allowance.

    The IMU's absolute yaw carries a constant offset (heading reference, mounting) of a few
    degrees that is the same in every frame. Weighting on it 10-15 times a second as if its
    errors were independent drags the whole cloud onto the biased heading: the true pose then
    explains the trunks worse than a shifted alias, and where no trunk is in view the estimate
    crabs sideways. So differences within +/- `bias_allowance_rad` cost nothing; beyond it the
    Gaussian with the paper's sigma still rejects the opposite direction and gross errors.
    """

    heading_sd_rad: float = 0.4
    bias_allowance_rad: float = math.radians(6.0)
    enabled: bool = True


@dataclass(frozen=True)
class Resampling:
    """KLD-sized systematic resampling (textbook Fox 2003 bound)."""

    bin_xy_m: float = 1.0
    bin_heading_rad: float = math.radians(10.0)
    kld_epsilon: float = 0.02
    kld_delta: float = 0.05
    # Floors on the resampled set. While the cloud is still multimodal, a KLD size of ~1000 leaves a
    # minority hypothesis (often the true one) a few dozen particles and resampling noise can
    # end it; once one cluster holds the weight, 1000 track it well. At 5000 the true pose, which
    # the trunks favoured by 27-41 log units over the alias the filter chose, still lost all its
    # particles on the hardest 900 m2 starts (docs/localization.md).
    min_particles: int = 15_000
    min_particles_converged: int = 1000
    max_particles: int = 400_000
    # Resample only when the effective sample size falls below this fraction of N: resampling
    # every frame throws away competing hypotheses by sampling noise alone.
    ess_threshold_frac: float = 0.5


@dataclass(frozen=True)
class Convergence:
    """Converged when the fewest histogram bins that hold (1 - tail_mass) of the weight form
    one connected component (6-connectivity, heading bins wrap) of at most `max_bins` bins.

    The tail lets a few stragglers not veto an otherwise converged cloud, while any competing
    hypothesis holding more than `tail_mass` of the weight keeps the filter unconverged.
    """

    bin_xy_m: float = 0.5
    bin_heading_rad: float = math.radians(10.0)
    max_bins: int = 16
    tail_mass: float = 0.01
    # The core's weighted position spread (its longer principal axis) must also be at most this.
    # Sixteen 0.5 m bins can hold two modes one tree (1 m) apart; their mean lies between the
    # trees. 0: no spread test.
    max_sd_m: float = 0.25
    # The first verdict after a (re)start also needs the tests to have held without a break over
    # this much travel: a lone cluster that is the truth stays one, an alias the trunks are turning
    # against usually does not. 0: the first frame that passes converges.
    hold_m: float = 0.0


@dataclass(frozen=True)
class FilterParams:
    particle_density_per_m2: float = 200.0
    min_clearance_m: float = 0.8  # no start particle closer than this to a mapped object
    motion: MotionNoise = field(default_factory=MotionNoise)
    trunk: TrunkLikelihood = field(default_factory=TrunkLikelihood)
    orientation: OrientationLikelihood = field(default_factory=OrientationLikelihood)
    camera: CameraView = field(default_factory=CameraView)
    resampling: Resampling = field(default_factory=Resampling)
    convergence: Convergence = field(default_factory=Convergence)
    # Point beside the vehicle (vehicle frame) whose nearest tree is "the tree we are beside".
    beside_offset_x_m: float = 0.0
    beside_offset_y_m: float = -1.3

    @classmethod
    def for_odometry(cls, odometry: str, **overrides) -> "FilterParams":
        """Defaults tuned for one odometry source (`wheel`, `wheel_imu`, `gnss`, `visual`)."""
        if odometry not in DEFAULT_MOTION_NOISE:
            raise ValueError(f"unknown odometry source {odometry!r}; "
                             f"choose one of {', '.join(DEFAULT_MOTION_NOISE)}")
        return replace(cls(motion=DEFAULT_MOTION_NOISE[odometry]), **overrides)


def as_dict(obj) -> dict:
    """A plain dict of a (nested) params dataclass, for logs and JSON."""
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = as_dict(v) if hasattr(v, "__dataclass_fields__") else v
    return out


# The filter parameters an operator may change while the appliance runs (the display's
# parameter form): "group.field" -> (lowest, highest, unit, what it does). Anything else
# (the camera view, which the view table is built from; the map clearance) needs a restart.
TUNABLE_PARAMS: dict[str, tuple[float, float, str, str]] = {
    "trunk.range_sd_m": (0.02, 1.0, "m", "spread of a detection's range about the mapped trunk's"),
    "trunk.bearing_sd_rad": (0.01, 0.5, "rad", "spread of a detection's bearing"),
    "trunk.width_sd_m": (0.002, 0.1, "m", "spread of a measured width about the mapped width"),
    "trunk.frame_tempering": (0.01, 1.0, "", "exponent on each frame's trunk likelihood (lower: more cautious)"),
    "trunk.detection_prob": (0.0, 0.99, "", "chance a trunk in view is detected (negative evidence)"),
    "orientation.heading_sd_rad": (0.05, 3.14, "rad", "spread of the IMU heading term"),
    "resampling.min_particles_converged": (200, 20000, "", "fewest particles once converged"),
}


def with_overrides(params: FilterParams, overrides: dict[str, float]) -> FilterParams:
    """`params` with some TUNABLE_PARAMS replaced; ValueError naming the first bad one."""
    groups: dict[str, dict[str, Any]] = {}
    for name, value in overrides.items():
        if name not in TUNABLE_PARAMS:
            raise ValueError(f"{name!r} is not a parameter that can be changed while running; "
                             f"choose from {', '.join(TUNABLE_PARAMS)}")
        lo, hi, unit, _ = TUNABLE_PARAMS[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name} must be a number (got {value!r})")
        if not lo <= value <= hi:
            raise ValueError(f"{name} must be between {lo:g} and {hi:g}{' ' + unit if unit else ''} (got {value:g})")
        group, field_name = name.split(".")
        current = getattr(getattr(params, group), field_name)
        groups.setdefault(group, {})[field_name] = type(current)(value)
    return replace(params, **{g: replace(getattr(params, g), **vals) for g, vals in groups.items()})
