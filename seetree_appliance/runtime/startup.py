"""Power-on autonomy: where the filter starts, and when it must start again (a kidnapped vehicle).

`choose_start` is the initialisation policy, in order of preference:

1. `checkpoint`: the last checkpointed pose, if `read_checkpoint` found it usable (same map,
   recent, converged) and no usable first fix lies more than `checkpoint_gnss_max_m` from it
   (the vehicle was moved while off): a small square around it, headings within a window
   around the saved heading, one direction;
2. `gnss`: the first usable GNSS fix (a fix, finite lat/lon, HDOP within the limit, inside
   the map's area): the paper's second protocol, a 10 m x 10 m square centred on the fix in
   the map frame, along the rows, headings +/-5 degrees about the row direction in both
   directions;
3. `configured`: the [startup] area_* keys when area_width_m and area_height_m are set, else
   the whole map: its bounding rectangle along the rows plus a margin, rows' direction both
   ways (or around the IMU heading when one is given). Capped at `max_particles`.

`LostDetector` watches the filter after every frame and says when it has lost the vehicle:

- `surprise`: after convergence, the trunk detections stop fitting the map where the cloud
  is. The fit of a frame is the mean per-detection log-likelihood of its detections at the
  cloud's best particles (`frame_fit`, the filter's own trunk model, untempered, floored,
  without negative evidence); the detector fires when its mean over the last
  `lost_window_frames` frames with detections falls below `lost_fit_threshold_log`;
- `unconverged`: converged once, then not converged over `lost_unconverged_m` of travel;
- `no_convergence`: a local (checkpoint or GNSS) start that has not converged within
  `start_timeout_m` of travel (the vehicle was moved while off, or the fix was far off).

The owner loop then re-initialises with `global_start` (the configured area or the whole map)
and calls `reset(global_start=True)`. After a checkpoint start the surprise test runs from the
first frame, not only after convergence.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError
from seetree_appliance.localization.params import StartArea
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.runtime.checkpoint import CheckpointPose, CheckpointRead, _check_keys, _from_mapping
from seetree_appliance.sensors.samples import GnssFix

_key = tomlschema.key

SOURCES = ("checkpoint", "gnss", "configured")


@dataclass(frozen=True)
class StartupSettings:
    """[startup] Where the filter starts at power-on, and when it re-initialises (lost)."""

    checkpoint_area_side_m: float = _key(2.0, unit="m", lo=0.2, hi=50.0,
                                         doc="side of the square around a checkpointed pose")
    checkpoint_sd_factor: float = _key(4.0, lo=0.0, hi=20.0,
                                       doc="the square is at least this many saved position SDs wide")
    checkpoint_heading_range_deg: float = _key(20.0, unit="deg", lo=1.0, hi=360.0,
                                               doc="heading window (full width) about the saved heading")
    checkpoint_gnss_max_m: float = _key(15.0, unit="m", lo=1.0, hi=10000.0,
                                        doc="a usable first fix farther than this from the checkpoint: moved while off")
    gnss_area_side_m: float = _key(10.0, unit="m", lo=1.0, hi=200.0,
                                   doc="side of the square about the first fix (the paper: 10 m, 100 m2)")
    gnss_heading_range_deg: float = _key(10.0, unit="deg", lo=1.0, hi=360.0,
                                         doc="heading window (full width) about the row direction, both ways")
    gnss_max_hdop: float = _key(5.0, lo=0.5, hi=50.0, doc="a first fix with a larger HDOP is not used")
    gnss_max_outside_m: float = _key(30.0, unit="m", lo=0.0, hi=10000.0,
                                     doc="a first fix farther than this outside the map's bounding box is not used")
    area_centre_x_m: float = _key(0.0, unit="m", lo=-1e6, hi=1e6, doc="configured start area centre (map frame, east)")
    area_centre_y_m: float = _key(0.0, unit="m", lo=-1e6, hi=1e6, doc="configured start area centre (map frame, north)")
    area_width_m: float = _key(0.0, unit="m", lo=0.0, hi=5000.0,
                               doc="configured area along its x axis; 0 = no configured area: the whole map")
    area_height_m: float = _key(0.0, unit="m", lo=0.0, hi=5000.0, doc="configured area along its y axis")
    area_rotation_deg: float = _key(0.0, unit="deg", lo=-360.0, hi=360.0,
                                    doc="configured area's rotation, CCW from grid east")
    global_heading_range_deg: float = _key(10.0, unit="deg", lo=1.0, hi=360.0,
                                           doc="configured/whole-map start: heading window about the rows, both ways")
    imu_heading_range_deg: float = _key(30.0, unit="deg", lo=1.0, hi=360.0,
                                        doc="configured/whole-map start with an IMU heading: window about it, one way")
    map_margin_m: float = _key(3.0, unit="m", lo=0.0, hi=100.0,
                               doc="the whole-map area extends this far beyond the outermost objects")
    particle_density_per_m2: float = _key(200.0, unit="1/m2", lo=1.0, hi=10000.0,
                                          doc="start particles per square metre (the filter's density)")
    max_particles: int = _key(300_000, lo=1000, hi=10_000_000,
                              doc="cap on start particles (a large map gets a lower density)")
    lost_window_frames: int = _key(30, lo=3, hi=1000,
                                   doc="frames with detections over which the trunk fit is averaged")
    lost_fit_threshold_log: float = _key(-3.0, lo=-50.0, hi=0.0,
                                         doc="lost below this mean log-likelihood per detection")
    lost_unconverged_m: float = _key(40.0, unit="m", lo=1.0, hi=10000.0,
                                     doc="lost when unconverged this far after having converged")
    start_timeout_m: float = _key(30.0, unit="m", lo=1.0, hi=10000.0,
                                  doc="a checkpoint/GNSS start not converged after this travel is abandoned")
    fit_particles: int = _key(128, lo=8, hi=100_000, doc="particles drawn by weight to score a frame's fit")
    recovery_area_side_m: float = _key(4.0, unit="m", lo=0.0, hi=200.0,
                                       doc="a converged filter whose detections stop fitting restarts in this "
                                           "square about its estimate first (a drift); 0: straight to the "
                                           "global start")
    recovery_max_shift_m: float = _key(2.0, unit="m", lo=0.1, hi=100.0,
                                       doc="a restart about the estimate that converges farther than this from it "
                                           "found a look-alike, not the drifted vehicle: go global")
    recovery_confirm_log: float = _key(-1.5, lo=-50.0, hi=0.0,
                                       doc="after a restart about the estimate converges, the mean fit of its next "
                                           "lost_window_frames frames must reach this (a drift found again fits "
                                           "well; a look-alike place fits worse)")
    recovery_timeout_m: float = _key(10.0, unit="m", lo=1.0, hi=10000.0,
                                     doc="a restart about the estimate not converged after this travel: go global "
                                         "(a drift is found again within a few metres)")

    def validate(self, source: str = "<settings>") -> "StartupSettings":
        """Self, or a ConfigError naming `source`, [startup] and the key."""
        _check_keys(self, "startup", source)
        if (self.area_width_m > 0) != (self.area_height_m > 0):
            key = "area_height_m" if self.area_width_m > 0 else "area_width_m"
            raise ConfigError(source, "set both area_width_m and area_height_m (or neither, for the whole map)",
                              section="startup", key=key)
        return self

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<dict>") -> "StartupSettings":
        return _from_mapping(cls, "startup", data, source).validate(source)


@dataclass(frozen=True)
class StartDecision:
    """Where to start: `source` is "checkpoint", "gnss" or "configured"; `n_particles` to pass
    to ParticleFilter.initialize (None: the filter's own density); `rejected` says why the
    preferred sources were passed over."""

    source: str
    area: StartArea
    reason: str
    n_particles: int | None = None
    rejected: tuple[str, ...] = ()

    @property
    def is_global(self) -> bool:
        return self.source == "configured"


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def row_heading_near(orchard_map: OrchardMap, x_m: float, y_m: float) -> float:
    """Direction (rad, CCW from grid east) of the row whose line passes nearest to a point."""
    best, h = math.inf, 0.0
    for axis in orchard_map.row_axes.values():
        d = abs(float(axis.across_m(np.array([[x_m, y_m]]))[0]))
        if d < best:
            best, h = d, axis.heading_rad
    return h


def mean_row_heading(orchard_map: OrchardMap) -> float:
    """The rows' mean direction (mod 180 degrees: rows run both ways), weighted by their object counts."""
    s = c = 0.0
    for r, axis in orchard_map.row_axes.items():
        n = float(np.count_nonzero(orchard_map.rows == r))
        s += n * math.sin(2 * axis.heading_rad)
        c += n * math.cos(2 * axis.heading_rad)
    return 0.5 * math.atan2(s, c)


def whole_map_area(orchard_map: OrchardMap, settings: StartupSettings,
                   imu_heading_rad: float | None = None) -> StartArea:
    """The map's bounding rectangle along its rows, plus `map_margin_m` on every side."""
    h = mean_row_heading(orchard_map)
    d = np.array([math.cos(h), math.sin(h)])
    n = np.array([-d[1], d[0]])
    xy = orchard_map.xy_m
    u, v = xy @ d, xy @ n
    m = settings.map_margin_m
    u0, u1, v0, v1 = u.min() - m, u.max() + m, v.min() - m, v.max() + m
    centre = d * (u0 + u1) / 2 + n * (v0 + v1) / 2
    return _with_heading(StartArea(float(centre[0]), float(centre[1]), float(u1 - u0), float(v1 - v0), h, h,
                                   math.radians(settings.global_heading_range_deg), True),
                         settings, imu_heading_rad)


def _with_heading(area: StartArea, settings: StartupSettings, imu_heading_rad: float | None) -> StartArea:
    if imu_heading_rad is None or not math.isfinite(imu_heading_rad):
        return area
    return StartArea(area.centre_x_m, area.centre_y_m, area.width_m, area.height_m, area.rotation_rad,
                     _wrap(float(imu_heading_rad)), math.radians(settings.imu_heading_range_deg), False)


def configured_area(settings: StartupSettings) -> StartArea | None:
    """The [startup] area_* keys as an area (headings about its rotation, both ways), or None."""
    if settings.area_width_m <= 0 or settings.area_height_m <= 0:
        return None
    r = math.radians(settings.area_rotation_deg)
    return StartArea(settings.area_centre_x_m, settings.area_centre_y_m, settings.area_width_m,
                     settings.area_height_m, r, r, math.radians(settings.global_heading_range_deg), True)


def _n_particles(area: StartArea, settings: StartupSettings) -> int:
    return int(max(1, min(settings.max_particles, round(settings.particle_density_per_m2 * area.area_m2))))


def global_start(orchard_map: OrchardMap, settings: StartupSettings, configured: StartArea | None = None,
                 imu_heading_rad: float | None = None, reason: str = "") -> StartDecision:
    """The "configured" start: `configured` (or the [startup] area keys), else the whole map."""
    area = configured if configured is not None else configured_area(settings)
    if area is not None:
        what = f"the configured area ({area.width_m:.0f} m x {area.height_m:.0f} m)"
        area = _with_heading(area, settings, imu_heading_rad)
    else:
        area = whole_map_area(orchard_map, settings, imu_heading_rad)
        what = f"the whole map ({area.width_m:.0f} m x {area.height_m:.0f} m along the rows)"
    if imu_heading_rad is not None and math.isfinite(imu_heading_rad):
        heading = "headings about the IMU heading"
    else:
        heading = "headings both ways" if area.both_directions else "headings one way"
    return StartDecision("configured", area, f"{reason + ': ' if reason else ''}{what}, {heading}",
                         _n_particles(area, settings))


def recovery_start(orchard_map: OrchardMap, settings: StartupSettings, verdict: "LostVerdict", estimate_xy_m,
                   last_source: str | None, travel_since_start_m: float, imu_heading_rad: float | None = None,
                   configured: StartArea | None = None) -> StartDecision:
    """Where to re-initialise after a lost verdict: escalate from local to global.

    Detections that stop fitting a converged filter are most often a drift of a metre or less
    (a long headland without trunks): a restart over `recovery_area_side_m` about the estimate
    finds the vehicle again within metres, where a global restart over an orchard of similar
    rows can lock onto a wrong row for a while. A kidnapped vehicle is not in that square: the
    local restart then fails (no convergence within `start_timeout_m`, or the fit fails again
    soon after), and the next verdict goes global."""
    reason = verdict.reason or verdict.trigger or "lost"
    side = settings.recovery_area_side_m
    fresh_failure = last_source == "recovery" and travel_since_start_m <= settings.start_timeout_m
    if verdict.trigger == "surprise" and side > 0 and estimate_xy_m is not None and not fresh_failure:
        x, y = (float(c) for c in estimate_xy_m)
        h = row_heading_near(orchard_map, x, y)
        area = _with_heading(StartArea(x, y, side, side, h, h, math.radians(settings.gnss_heading_range_deg), True),
                             settings, imu_heading_rad)
        return StartDecision("recovery", area, f"{reason}: {side:.0f} m x {side:.0f} m about the estimate "
                                               f"({x:.1f}, {y:.1f}) first", _n_particles(area, settings))
    d = global_start(orchard_map, settings, configured, imu_heading_rad, reason=reason)
    return StartDecision("global", d.area, d.reason, d.n_particles)


def fix_xy_m(fix: GnssFix | None, orchard_map: OrchardMap) -> tuple[float, float] | None:
    """The fix's position in the map frame, or None for a fix without a usable position."""
    if fix is None or fix.lat_deg is None or fix.lon_deg is None:
        return None
    try:
        lat, lon = float(fix.lat_deg), float(fix.lon_deg)
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(lat) and math.isfinite(lon) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return None
    x, y = orchard_map.frame.to_xy(lon, lat)
    x, y = float(x), float(y)
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    return x, y


def gnss_problem(fix: GnssFix | None, orchard_map: OrchardMap, settings: StartupSettings) -> str | None:
    """Why a first fix cannot place the start area (None: it can)."""
    if fix is None:
        return "no GNSS fix yet"
    try:
        quality = int(fix.fix_quality)
        hdop = float(fix.hdop) if fix.hdop is not None else math.inf
    except (TypeError, ValueError):
        return f"GNSS fix with unusable fields (quality {fix.fix_quality!r}, HDOP {fix.hdop!r})"
    if quality <= 0:
        return "GNSS reports no fix (quality 0)"
    xy = fix_xy_m(fix, orchard_map)
    if xy is None:
        return f"GNSS fix without a valid position (lat {fix.lat_deg!r}, lon {fix.lon_deg!r})"
    if not math.isfinite(hdop) or hdop > settings.gnss_max_hdop:
        return f"GNSS HDOP {fix.hdop!r} above {settings.gnss_max_hdop:g}"
    x0, y0, x1, y1 = orchard_map.bounds_m()
    out = math.hypot(max(x0 - xy[0], 0.0, xy[0] - x1), max(y0 - xy[1], 0.0, xy[1] - y1))
    if out > settings.gnss_max_outside_m:
        return f"GNSS fix {out:.0f} m outside the map"
    return None


def checkpoint_contradicted(pose: CheckpointPose, fix: GnssFix | None, orchard_map: OrchardMap,
                            settings: StartupSettings) -> str | None:
    """Why a usable GNSS fix says the vehicle is not at the checkpointed pose (None: it agrees,
    or there is no usable fix). Call it also when the first fix arrives after a checkpoint start."""
    if gnss_problem(fix, orchard_map, settings) is not None:
        return None
    gx, gy = fix_xy_m(fix, orchard_map)
    d = math.hypot(gx - pose.x_m, gy - pose.y_m)
    if d <= settings.checkpoint_gnss_max_m:
        return None
    return (f"checkpoint contradicted: the first GNSS fix is {d:.0f} m from it "
            f"(limit {settings.checkpoint_gnss_max_m:g} m; moved while off?)")


def choose_start(checkpoint: CheckpointRead | CheckpointPose | None, first_fix: GnssFix | None,
                 configured: StartArea | None, orchard_map: OrchardMap, settings: StartupSettings | None = None,
                 imu_heading_rad: float | None = None) -> StartDecision:
    """The power-on start: checkpoint, else first GNSS fix, else configured area / whole map."""
    settings = settings or StartupSettings()
    rejected: list[str] = []
    pose = checkpoint.pose if isinstance(checkpoint, CheckpointRead) else checkpoint
    moved = checkpoint_contradicted(pose, first_fix, orchard_map, settings) if pose is not None else None
    if moved is not None:
        rejected.append(moved)
        pose = None
    if pose is not None:
        side = max(settings.checkpoint_area_side_m,
                   settings.checkpoint_sd_factor * max(pose.sd_x_m, pose.sd_y_m))
        h = _wrap(pose.heading_rad)
        area = StartArea(pose.x_m, pose.y_m, side, side, h, h, math.radians(settings.checkpoint_heading_range_deg),
                         False)
        known_age = isinstance(checkpoint, CheckpointRead) and checkpoint.age_s is not None
        age = f"{checkpoint.age_s:.0f} s old, " if known_age else ""
        return StartDecision("checkpoint", area,
                             f"checkpoint ({age}row {pose.row}, tree {pose.tree_id}): {side:.1f} m square, "
                             f"heading {math.degrees(h):.0f} +/- {settings.checkpoint_heading_range_deg / 2:.0f} deg",
                             _n_particles(area, settings))
    if moved is None and isinstance(checkpoint, CheckpointRead):
        rejected.append(f"checkpoint {checkpoint.reason}: {checkpoint.detail}")
    elif checkpoint is None:
        rejected.append("no checkpoint")
    problem = gnss_problem(first_fix, orchard_map, settings)
    if problem is None:
        gx, gy = fix_xy_m(first_fix, orchard_map)
        h = row_heading_near(orchard_map, gx, gy)
        side = settings.gnss_area_side_m
        area = StartArea(gx, gy, side, side, h, h, math.radians(settings.gnss_heading_range_deg), True)
        return StartDecision("gnss", area,
                             f"first GNSS fix (HDOP {float(first_fix.hdop):.1f}): {side:.0f} m x {side:.0f} m "
                             f"along the rows, both directions (passed over: {'; '.join(rejected)})",
                             _n_particles(area, settings), tuple(rejected))
    rejected.append(problem)
    d = global_start(orchard_map, settings, configured, imu_heading_rad, reason="; ".join(rejected))
    return StartDecision(d.source, d.area, d.reason, d.n_particles, tuple(rejected))


# -- the lost detector ------------------------------------------------------------------------------

def frame_fit(pf, obs_xy_m, obs_width_m, obs_is_post, rng: np.random.Generator, n_particles: int = 128) -> float | None:
    """Mean log-likelihood per detection of one frame's detections at the cloud's best particles.

    Read-only on the filter: `n_particles` particles are drawn by weight (with `rng`, not the
    filter's generator), each detection is placed in the map from each of them and scored with
    the filter's trunk model (range/bearing Gaussians, width term with its floor, class
    mismatch, floored per detection; untempered; no negative evidence); the particles' frame
    likelihoods are averaged (log-mean-exp) and divided by the number of detections. About
    -0.3 on the right trunks; near the floor (-6) when the detections fall between trunks.
    None for a frame without detections.
    """
    obs = np.asarray(obs_xy_m, float).reshape(-1, 2)
    m = len(obs)
    if m == 0 or pf.n_particles == 0:
        return None
    w = pf.weights()
    idx = rng.choice(pf.n_particles, size=min(n_particles, pf.n_particles), p=w)
    px, py, th = pf.x[idx, None], pf.y[idx, None], pf.th[idx, None]
    c, s = np.cos(th), np.sin(th)
    ox, oy = obs[:, 0][None, :], obs[:, 1][None, :]
    wx, wy = c * ox - s * oy, s * ox + c * oy
    gx, gy = px + wx, py + wy
    k = pf.grid.query(gx, gy)
    mxy = pf.map.xy_m
    ex, ey = mxy[k, 0] - gx, mxy[k, 1] - gy
    r = np.maximum(np.hypot(ox, oy), 1e-6)
    along = (wx * ex + wy * ey) / r
    cross = (wx * ey - wy * ex) / r
    ra = r + along
    dr = np.hypot(ra, cross) - r
    db = np.arctan2(cross, ra)
    tp = pf.params.trunk
    ll = -0.5 * (dr ** 2 / tp.range_sd_m ** 2 + db ** 2 / tp.bearing_sd_rad ** 2)
    if tp.include_width:
        dw = np.asarray(obs_width_m, float)[None, :] - pf.map.width_m[k]
        ll = ll + np.maximum(-0.5 * dw ** 2 / tp.width_sd_m ** 2, tp.width_floor_log)
    ll = ll + np.where(np.asarray(obs_is_post, bool)[None, :] != pf.map.is_post[k], tp.class_mismatch_log, 0.0)
    total = np.maximum(ll, tp.floor_log).sum(axis=1)
    top = float(total.max())
    return (top + math.log(float(np.mean(np.exp(total - top))))) / m


@dataclass(frozen=True)
class LostVerdict:
    """The detector's answer for one frame."""

    lost: bool
    trigger: str | None  # "surprise", "unconverged", "no_convergence"; None when not lost
    reason: str
    fit_log: float | None  # the windowed mean fit per detection (None before any detection)


class LostDetector:
    """Decides from the filter, frame by frame, that the vehicle is no longer where the filter thinks.

    Call `update(pf, obs..., distance_m)` after each frame's update; `distance_m` is that frame's
    odometry distance (its absolute value is accumulated). After a `lost` verdict, re-initialise
    (`global_start`) and call `reset(global_start=True)`.
    """

    def __init__(self, settings: StartupSettings | None = None, seed: int = 0) -> None:
        self.settings = (settings or StartupSettings()).validate()
        self._rng = np.random.default_rng([seed, 4242])
        self.reset(global_start=False)

    def reset(self, global_start: bool, start_source: str | None = None,
              recovery_origin_xy: tuple[float, float] | None = None) -> None:
        """A new start: forget the fits. `global_start` disables the no-convergence timeout; after
        a "checkpoint" start the fit is watched from the first frame (the cloud is small, so
        its sample is representative: a vehicle moved while off shows at once). A "recovery"
        start passes the estimate it restarted about: converging farther from it than
        `recovery_max_shift_m` (after the travel since) is a lost verdict too."""
        self.recovery_origin_xy = recovery_origin_xy if start_source == "recovery" else None
        self.recovering = start_source == "recovery"
        self.confirm_fits: list[float] | None = None
        self.fits: deque[float] = deque(maxlen=self.settings.lost_window_frames)
        self.global_start = bool(global_start)
        self.watch_from_start = start_source == "checkpoint"
        self.ever_converged = False
        self.travel_since_start_m = 0.0
        self.travel_unconverged_m = 0.0
        self.last: LostVerdict = LostVerdict(False, None, "starting", None)

    @property
    def fit_log(self) -> float | None:
        return float(np.mean(self.fits)) if self.fits else None

    @property
    def trusted(self) -> bool:
        """Converged and the fit is fine: the pose may be checkpointed."""
        f = self.fit_log
        return self.ever_converged and not self.last.lost and (f is None or f > self.settings.lost_fit_threshold_log)

    def update(self, pf, obs_xy_m, obs_width_m, obs_is_post, distance_m: float = 0.0) -> LostVerdict:
        st = self.settings
        step = abs(float(distance_m)) if math.isfinite(distance_m) else 0.0
        self.travel_since_start_m += step
        converged = bool(pf.converged)
        if converged:
            self.ever_converged = True
            self.travel_unconverged_m = 0.0
        elif self.ever_converged:
            self.travel_unconverged_m += step
        fit = frame_fit(pf, obs_xy_m, obs_width_m, obs_is_post, self._rng, st.fit_particles)
        if fit is not None:
            self.fits.append(fit)
        mean = self.fit_log
        verdict = LostVerdict(False, None, "converged" if converged else "localizing", mean)
        shift = None
        if self.recovery_origin_xy is not None:
            # Carry the old estimate along with the odometry (heading: the new cloud's, which the
            # IMU constrains), so that the shift is the correction, not the travel since.
            est = pf.estimate()
            d = float(distance_m) if math.isfinite(distance_m) else 0.0
            ox, oy = self.recovery_origin_xy
            self.recovery_origin_xy = (ox + d * math.cos(est.heading_rad), oy + d * math.sin(est.heading_rad))
            if converged:
                shift = math.hypot(est.x_m - self.recovery_origin_xy[0], est.y_m - self.recovery_origin_xy[1])
            if shift is not None and shift <= st.recovery_max_shift_m:
                self.recovery_origin_xy = None  # a drift found again, if the fit confirms it
                self.confirm_fits = []
        elif self.confirm_fits is not None and fit is not None:
            self.confirm_fits.append(fit)
        confirm = (float(np.mean(self.confirm_fits)) if self.confirm_fits is not None
                   and len(self.confirm_fits) >= st.lost_window_frames else None)
        if confirm is not None and confirm >= st.recovery_confirm_log:
            self.confirm_fits = None  # confirmed: an ordinary converged filter from here
            self.recovering = False
        if shift is not None and shift > st.recovery_max_shift_m:
            verdict = LostVerdict(True, "recovery_moved",
                                  f"the restart about the estimate converged {shift:.1f} m from it (more than "
                                  f"{st.recovery_max_shift_m:g} m: a look-alike place, not a drift)", mean)
        elif confirm is not None and confirm < st.recovery_confirm_log:
            verdict = LostVerdict(True, "recovery_unconfirmed",
                                  f"the restart about the estimate converged, but its detections fit only "
                                  f"{confirm:.2f} per detection over {len(self.confirm_fits)} frames (confirmation "
                                  f"needs {st.recovery_confirm_log:g}): a look-alike place", mean)
        elif ((self.ever_converged or self.watch_from_start) and mean is not None
                and len(self.fits) >= st.lost_window_frames
                and mean < st.lost_fit_threshold_log):
            verdict = LostVerdict(True, "surprise",
                                  f"detections do not fit the map at the estimate: mean log-likelihood "
                                  f"{mean:.2f} per detection over {len(self.fits)} frames "
                                  f"(threshold {st.lost_fit_threshold_log:g})", mean)
        elif self.ever_converged and self.travel_unconverged_m > st.lost_unconverged_m:
            verdict = LostVerdict(True, "unconverged",
                                  f"not converged for {self.travel_unconverged_m:.0f} m since the last convergence "
                                  f"(limit {st.lost_unconverged_m:g} m)", mean)
        elif (not self.global_start and not self.ever_converged
              and self.travel_since_start_m > (limit := st.recovery_timeout_m if self.recovering else st.start_timeout_m)):
            verdict = LostVerdict(True, "no_convergence",
                                  f"a local {'restart' if self.recovering else 'start'} did not converge within "
                                  f"{self.travel_since_start_m:.0f} m (limit {limit:g} m)", mean)
        self.last = verdict
        return verdict
