"""The particle filter over a map of trunks: pure numpy/numba, an injected RNG, no threads or I/O.

Use: `initialize(area)`, then per camera frame `predict(...)` with the odometry increment since
the last frame, and `update(...)` when trunks were detected. `estimate()` gives the answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from seetree_appliance.localization import kernels, resampling
from seetree_appliance.localization.params import FilterParams, MotionNoise, StartArea
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.orchard.nearest import GridIndex
from seetree_appliance.localization.view_table import ViewTable


# float32 storage halves the memory traffic of every pass over the particles; the kernels
# compute in float64. Positions of a few hundred metres keep ~30 um resolution.
STATE_DTYPE = np.float64


@dataclass(frozen=True)
class Estimate:
    """What the filter believes, as one immutable snapshot."""

    x_m: float
    y_m: float
    heading_rad: float
    sd_x_m: float
    sd_y_m: float
    sd_heading_rad: float
    converged: bool
    n_particles: int
    row: int | None = None
    tree_id: int | None = None
    along_row_m: float | None = None


def _circular_mean(a: np.ndarray) -> tuple[float, float]:
    s, c = float(np.mean(np.sin(a))), float(np.mean(np.cos(a)))
    r = min(1.0, math.hypot(s, c))
    return math.atan2(s, c), math.sqrt(max(0.0, -2.0 * math.log(max(r, 1e-12))))


class ParticleFilter:
    def __init__(self, orchard_map: OrchardMap, params: FilterParams, rng: np.random.Generator,
                 grid: GridIndex | None = None, view_table: ViewTable | None = None) -> None:
        self.map = orchard_map
        self.params = params
        self.rng = rng
        self.grid = grid if grid is not None else GridIndex.build(orchard_map.xy_m)
        xy = np.ascontiguousarray(orchard_map.xy_m, dtype=np.float64)
        self._map_x = np.ascontiguousarray(xy[:, 0])
        self._map_y = np.ascontiguousarray(xy[:, 1])
        self._map_w = np.ascontiguousarray(orchard_map.width_m, dtype=np.float64)
        self._map_is_post = np.ascontiguousarray(orchard_map.is_post, dtype=np.bool_)
        cam = params.camera
        g = self.grid
        self.view_table = view_table or ViewTable.build(orchard_map.xy_m, cam, g.origin_x_m, g.origin_y_m,
                                                        g.nx, g.ny, g.cell_m)
        vt = self.view_table
        self._view_grid = np.array([vt.origin_x_m, vt.origin_y_m, 1.0 / vt.cell_m, vt.nx, vt.ny, vt.n_heading],
                                   np.float64)
        self._view = np.array([cam.mount_x_m, cam.mount_y_m, math.cos(cam.mount_yaw_rad),
                               math.sin(cam.mount_yaw_rad), cam.min_depth_m + cam.depth_margin_m,
                               cam.max_depth_m - cam.depth_margin_m,
                               math.tan(max(cam.hfov_rad / 2 - cam.bearing_margin_rad, 0.0))])
        self._set_state(np.empty((5, 0), STATE_DTYPE))
        self.logw = np.empty(0)
        self.converged = False
        self.last_kld_bins = 0
        self._reset_hold()

    def _set_state(self, state: np.ndarray) -> None:
        """Particles live in one (5, N) array: x, y, heading, cos(heading), sin(heading)."""
        self.state = state
        self.x, self.y, self.th, self.cos_th, self.sin_th = state

    # -- initialisation ---------------------------------------------------------------------
    def initialize(self, area: StartArea, n_particles: int | None = None) -> None:
        """Fill a rotated rectangle uniformly, keeping clear of mapped objects."""
        n_target = n_particles or max(1, int(self.params.particle_density_per_m2 * area.area_m2))
        xs, ys = [], []
        have = 0
        for _ in range(8):  # top up what the clearance test removed
            draw = int((n_target - have) * 1.3) + 16
            u = self.rng.uniform(-0.5, 0.5, size=(draw, 2)) * (area.width_m, area.height_m)
            c, s = math.cos(area.rotation_rad), math.sin(area.rotation_rad)
            px = area.centre_x_m + c * u[:, 0] - s * u[:, 1]
            py = area.centre_y_m + s * u[:, 0] + c * u[:, 1]
            keep = self.grid.distance_m(px, py) >= self.params.min_clearance_m
            xs.append(px[keep])
            ys.append(py[keep])
            have += int(keep.sum())
            if have >= n_target:
                break
        px = np.concatenate(xs)[:n_target]
        py = np.concatenate(ys)[:n_target]
        n = len(px)
        th = area.heading_centre_rad + self.rng.uniform(-0.5, 0.5, n) * area.heading_range_rad
        if area.both_directions:
            # Half (rounded either way: odd counts are fine) face the other way down the row.
            th[n // 2:] -= math.pi
        th = (th + math.pi) % (2 * math.pi) - math.pi
        # Store particles in spatial order (0.5 m tiles, row by row): systematic resampling keeps
        # the order, so the map lookups of neighbouring particles stay in cache.
        tile = (np.floor(py / 0.5) * 1_000_003 + np.floor(px / 0.5))
        order = np.argsort(tile, kind="stable")
        px, py, th = px[order], py[order], th[order]
        self._set_state(np.stack([px, py, th, np.cos(th), np.sin(th)]).astype(STATE_DTYPE))
        self.logw = np.zeros(n)
        self.converged = False
        self._reset_hold()

    def _reset_hold(self) -> None:
        self._passing = False  # the convergence tests pass now (before the hold)
        self._held_m = 0.0  # travel since they began to pass without a break
        self._ever_converged = False  # since the last initialisation: later verdicts need no hold

    @property
    def tracking(self) -> bool:
        """Converged at least once since the last initialisation (MotionNoise's tracking terms)."""
        return self._ever_converged

    @property
    def n_particles(self) -> int:
        return len(self.x)

    # -- motion -----------------------------------------------------------------------------
    def predict(self, distance_m: float, dheading_rad: float, dt_s: float,
                noise: MotionNoise | None = None, noise_scale: float = 1.0) -> None:
        """Apply an odometry increment (distance along the heading, heading change) with noise."""
        nm = noise or self.params.motion
        sq = math.sqrt(max(dt_s, 0.0))
        sd_d = noise_scale * (nm.distance_sd_frac * abs(distance_m) + nm.distance_sd_m_per_sqrt_s * sq)
        per_m, per_sqrt_s = nm.heading_sd_rad_per_m, nm.heading_sd_rad_per_sqrt_s
        if self._ever_converged:  # tracking, not searching (MotionNoise)
            if nm.tracking_heading_sd_rad_per_m is not None:
                per_m = nm.tracking_heading_sd_rad_per_m
            if nm.tracking_heading_sd_rad_per_sqrt_s is not None:
                per_sqrt_s = nm.tracking_heading_sd_rad_per_sqrt_s
        sd_th = noise_scale * (nm.heading_sd_frac * abs(dheading_rad) + per_m * abs(distance_m)
                               + per_sqrt_s * sq)
        if self._passing:
            self._held_m += abs(distance_m)
        kernels.motion_update(self.x, self.y, self.th, self.cos_th, self.sin_th, float(distance_m),
                              float(dheading_rad), sd_d, sd_th, self.rng)

    # -- measurement ------------------------------------------------------------------------
    def weight_trunks(self, obs_xy_m: np.ndarray, obs_width_m: np.ndarray, obs_is_post: np.ndarray) -> None:
        obs_xy_m = np.asarray(obs_xy_m, np.float64).reshape(-1, 2)
        tp = self.params.trunk
        miss_log = math.log(1.0 - tp.detection_prob) if tp.negative_evidence else 0.0
        if len(obs_xy_m) == 0 and miss_log == 0.0:
            return
        g = self.grid
        vt = self.view_table
        # Writable C arrays always: numba compiles a separate kernel for read-only inputs (the
        # perception worker freezes its arrays), which cost a second of GIL-holding compile mid-run.
        req = ("C", "W")
        kernels.trunk_loglik(
            self.x, self.y, self.th, self.cos_th, self.sin_th,
            np.require(obs_xy_m[:, 0], np.float64, req), np.require(obs_xy_m[:, 1], np.float64, req),
            np.require(obs_width_m, np.float64, req),
            np.require(obs_is_post, np.bool_, req),
            g.nearest, g.origin_x_m, g.origin_y_m, 1.0 / g.cell_m,
            self._map_x, self._map_y, self._map_w, self._map_is_post,
            1.0 / tp.range_sd_m ** 2, 1.0 / tp.bearing_sd_rad ** 2,
            (1.0 / tp.width_sd_m ** 2) if tp.include_width else 0.0, tp.width_floor_log,
            tp.floor_log, tp.class_mismatch_log, tp.frame_tempering,
            vt.offsets, vt.candidates, self._view_grid, self._view, miss_log, self.logw)

    def weight_orientation(self, heading_rad: float) -> None:
        op = self.params.orientation
        if op.enabled:
            kernels.orientation_loglik(self.th, float(heading_rad), 1.0 / op.heading_sd_rad ** 2,
                                       op.bias_allowance_rad, self.logw)

    def weights(self) -> np.ndarray:
        """Normalised weights (float64, sum 1)."""
        return kernels.normalized_weights(self.logw)

    def effective_sample_size(self, w: np.ndarray | None = None) -> float:
        w = self.weights() if w is None else w
        return float(1.0 / np.dot(w, w))

    def kld_masses(self, w: np.ndarray) -> np.ndarray:
        return resampling.kld_bin_masses(self.x, self.y, self.th, w, self.params.resampling)

    def resample(self, w: np.ndarray | None = None, masses: np.ndarray | None = None) -> None:
        """KLD-sized systematic resampling; weights become uniform."""
        w = self.weights() if w is None else w
        state, self.last_kld_bins = resampling.resample(self.state, w, self.params.resampling, self.rng,
                                                        masses, converged=self.converged)
        self._set_state(state)
        self.logw = np.zeros(len(self.x))

    def check_convergence(self, w: np.ndarray | None = None, masses: np.ndarray | None = None) -> bool:
        """Convergence of the weighted set; `masses` (its KLD histogram) allows a quick rejection."""
        w = self.weights() if w is None else w
        if masses is not None and not resampling.could_be_converged(masses, self.params.resampling,
                                                                     self.params.convergence):
            self.converged = False
        else:
            cfg = self.params.convergence
            cells = resampling.core_cells(self.x, self.y, self.th, w, cfg)
            self.converged = resampling.cells_form_one_cluster(cells, cfg)
            if self.converged and cfg.max_sd_m > 0:
                self.converged = self.core_spread_m(w, cells) <= cfg.max_sd_m
        passing = self.converged
        if passing and not self._passing:
            self._held_m = 0.0
        self._passing = passing
        if passing and not self._ever_converged:
            self.converged = self._held_m >= self.params.convergence.hold_m
        self._ever_converged = self._ever_converged or self.converged
        return self.converged

    def core_spread_m(self, w: np.ndarray | None = None, cells: np.ndarray | None = None) -> float:
        """Standard deviation along the longer principal axis of the core's weighted positions
        (`cells`: the core's bins when already found)."""
        w = self.weights() if w is None else w
        if cells is None:
            sel = self._core_cluster(w)
        else:
            sel = resampling.in_cells(self.x, self.y, self.th, cells, self.params.convergence)
        ws = w[sel]
        total = float(ws.sum())
        if total <= 0:
            return math.inf
        ws = ws / total
        dx = self.x[sel] - float(np.dot(ws, self.x[sel]))
        dy = self.y[sel] - float(np.dot(ws, self.y[sel]))
        sxx, syy, sxy = float(np.dot(ws, dx * dx)), float(np.dot(ws, dy * dy)), float(np.dot(ws, dx * dy))
        # Largest eigenvalue of [[sxx, sxy], [sxy, syy]].
        half_trace = 0.5 * (sxx + syy)
        return math.sqrt(max(half_trace + math.sqrt(max(half_trace ** 2 - (sxx * syy - sxy * sxy), 0.0)), 0.0))

    def update(self, obs_xy_m: np.ndarray, obs_width_m: np.ndarray, obs_is_post: np.ndarray,
               imu_heading_rad: float | None = None) -> bool:
        """Weight on the detections (and IMU heading), test convergence of the weighted set, and
        resample (KLD-sized) when the effective sample size has dropped."""
        self.weight_trunks(obs_xy_m, obs_width_m, obs_is_post)
        if imu_heading_rad is not None:
            self.weight_orientation(imu_heading_rad)
        w = self.weights()
        masses = self.kld_masses(w)
        converged = self.check_convergence(w, masses)
        if self.effective_sample_size(w) < self.params.resampling.ess_threshold_frac * len(w):
            self.resample(w, masses)
        return converged

    # -- estimate ---------------------------------------------------------------------------
    def estimate(self) -> Estimate:
        """Weighted mean of the converged core (the densest cluster before convergence), with
        its spread.

        The convergence test lets up to `tail_mass` of the weight lie outside the core. Those
        stragglers can be tens of metres away, so averaging all particles pulled the estimate
        by up to half a metre off a cloud sitting on the right trunks.
        """
        x, y, th = self.x, self.y, self.th
        w = kernels.normalized_weights(self.logw) if len(self.logw) == len(x) else np.full(len(x), 1.0 / max(len(x), 1))
        if len(x) > 0:
            sel = self._core_cluster(w) if self.converged else self._densest_cluster()
            x, y, th, w = x[sel], y[sel], th[sel], w[sel]
        if len(w) and w.sum() > 0:
            w = w / w.sum()
            mx, my = float(np.dot(w, x)), float(np.dot(w, y))
        else:
            mx, my = float(np.mean(x)), float(np.mean(y))
        mh, sdh = _circular_mean(th)
        row = tree_id = along = None
        if len(self.map):
            c, s = math.cos(mh), math.sin(mh)
            bx = mx + c * self.params.beside_offset_x_m - s * self.params.beside_offset_y_m
            by = my + s * self.params.beside_offset_x_m + c * self.params.beside_offset_y_m
            k = int(self.grid.query(np.array([bx]), np.array([by]))[0])
            obj = self.map.objects[k]
            row, tree_id = obj.row, obj.id
            along = float(self.map.row_axes[obj.row].along_m(np.array([[mx, my]]))[0])
        return Estimate(mx, my, mh, float(np.std(x)), float(np.std(y)), sdh, self.converged,
                        self.n_particles, row, tree_id, along)

    def _core_cluster(self, w: np.ndarray) -> np.ndarray:
        """Particles in the bins that hold (1 - tail_mass) of the weight: the converged cluster."""
        cfg = self.params.convergence
        cells = resampling.core_cells(self.x, self.y, self.th, w, cfg)
        sel = resampling.in_cells(self.x, self.y, self.th, cells, cfg) if len(cells) else np.zeros(len(w), bool)
        return sel if sel.any() else np.ones(len(self.x), bool)

    def _densest_cluster(self) -> np.ndarray:
        """Particles within 1 m and 30 degrees of the heaviest convergence bin."""
        cfg = self.params.convergence
        nh = resampling.n_heading_bins(cfg.bin_heading_rad)
        cells, mass = kernels.bin_mass(self.x, self.y, self.th, self.weights(), cfg.bin_xy_m, nh)
        i, j, l = cells[int(np.argmax(mass))]
        cx, cy = (i + 0.5) * cfg.bin_xy_m, (j + 0.5) * cfg.bin_xy_m
        ch = -math.pi + (l + 0.5) * 2 * math.pi / nh
        dh = np.abs((self.th - ch + math.pi) % (2 * math.pi) - math.pi)
        sel = (np.hypot(self.x - cx, self.y - cy) < 1.0) & (dh < math.radians(30))
        return sel if sel.any() else np.ones(len(self.x), bool)

    def particle_sample(self, n: int = 2000, rng: np.random.Generator | None = None) -> np.ndarray:
        """(n, 3) random subset of particles, for plotting and the display.

        Uses its own generator (not the filter's), so looking never changes the filter's run.
        """
        rng = rng or np.random.default_rng(self.n_particles)
        k = min(n, self.n_particles)
        idx = rng.choice(self.n_particles, size=k, replace=False) if k < self.n_particles else slice(None)
        return np.column_stack([self.x[idx], self.y[idx], self.th[idx]])
