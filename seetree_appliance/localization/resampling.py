"""KLD-sized systematic resampling and the occupancy-histogram convergence test."""

from __future__ import annotations

import math
from collections import deque
from statistics import NormalDist

import numpy as np

from seetree_appliance.localization import kernels
from seetree_appliance.localization.params import Convergence, Resampling


def n_heading_bins(bin_heading_rad: float) -> int:
    return max(1, int(round(2.0 * math.pi / bin_heading_rad)))


def kld_sample_size(k_bins: int, epsilon: float, delta: float) -> int:
    """Fox (2003) KLD bound: samples so the KL error stays below epsilon with prob. 1 - delta.

    The original put z inside the square root (sqrt(2z/(9(k-1)))); this is the textbook
    z*sqrt(2/(9(k-1))).
    """
    if k_bins <= 1:
        return 1
    z = NormalDist().inv_cdf(1.0 - delta)
    km1 = k_bins - 1
    a = 2.0 / (9.0 * km1)
    return int(math.ceil(km1 / (2.0 * epsilon) * (1.0 - a + math.sqrt(a) * z) ** 3))


def kld_bin_masses(x, y, th, weights, cfg: Resampling) -> np.ndarray:
    """Weight mass per occupied KLD bin (also the convergence test's quick rejection)."""
    return kernels.bin_mass_values(x, y, th, weights, cfg.bin_xy_m, n_heading_bins(cfg.bin_heading_rad))


def resample(state: np.ndarray, weights: np.ndarray, cfg: Resampling, rng: np.random.Generator,
             masses: np.ndarray | None = None, converged: bool = False):
    """KLD-size the next set from the weighted one, then draw it by systematic resampling.

    `state` is the (rows, N) particle array whose first three rows are x, y, heading.
    k = the bins a resample of the current size would occupy: those holding >= 1/N of the mass.
    The size is floored at `min_particles`, or `min_particles_converged` once converged.
    Returns (new state, k).
    """
    if masses is None:
        masses = kld_bin_masses(state[0], state[1], state[2], weights, cfg)
    k = int(np.count_nonzero(masses >= 1.0 / state.shape[1]))
    n = kld_sample_size(k, cfg.kld_epsilon, cfg.kld_delta)
    floor = cfg.min_particles_converged if converged else cfg.min_particles
    n = int(min(max(n, floor), cfg.max_particles))
    return kernels.systematic_resample_state(state, weights, n, float(rng.random())), k


def core_cells(x, y, th, weights, cfg: Convergence) -> np.ndarray:
    """(K, 3) the fewest bins holding at least (1 - tail_mass) of the weight (heaviest first)."""
    cells, mass = kernels.bin_mass(x, y, th, weights, cfg.bin_xy_m, n_heading_bins(cfg.bin_heading_rad))
    if len(mass) == 0:
        return cells
    total = float(mass.sum())
    need = (1.0 - cfg.tail_mass) * total
    # Only the heaviest max_bins + 1 bins matter for the verdict, so avoid a full sort.
    k = min(len(mass), cfg.max_bins + 1)
    top = np.argpartition(-mass, k - 1)[:k] if k < len(mass) else np.arange(len(mass))
    top = top[np.argsort(-mass[top])]
    cum = np.cumsum(mass[top])
    n_core = int(np.searchsorted(cum, need * (1 - 1e-12))) + 1
    if n_core > k:  # even the heaviest max_bins + 1 bins fall short
        return cells[top]
    return cells[top[:n_core]]


def connected_components(cells: np.ndarray, n_heading: int) -> list[list[int]]:
    """Face-connected (6-neighbour) components of occupied bins; heading bins wrap around."""
    index = {tuple(c): k for k, c in enumerate(cells.tolist())}
    seen = [False] * len(cells)
    components = []
    for start in range(len(cells)):
        if seen[start]:
            continue
        seen[start] = True
        comp, queue = [], deque([start])
        while queue:
            k = queue.popleft()
            comp.append(k)
            i, j, l = cells[k]
            for nb in ((i + 1, j, l), (i - 1, j, l), (i, j + 1, l), (i, j - 1, l),
                       (i, j, (l + 1) % n_heading), (i, j, (l - 1) % n_heading)):
                q = index.get(nb)
                if q is not None and not seen[q]:
                    seen[q] = True
                    queue.append(q)
        components.append(comp)
    return components


def could_be_converged(kld_masses: np.ndarray, kld_cfg: Resampling, cfg: Convergence) -> bool:
    """Quick necessary condition from the KLD histogram, exact when its bins nest the
    convergence bins: the core's <= max_bins bins lie in <= max_bins KLD bins, which must then
    hold (1 - tail_mass) of the weight."""
    ratio = kld_cfg.bin_xy_m / cfg.bin_xy_m
    if abs(ratio - round(ratio)) > 1e-9 or abs(kld_cfg.bin_heading_rad - cfg.bin_heading_rad) > 1e-12:
        return True  # bins do not nest: no shortcut
    k = min(cfg.max_bins, len(kld_masses))
    if k == 0:
        return False
    top = np.partition(kld_masses, len(kld_masses) - k)[len(kld_masses) - k:]
    return float(top.sum()) >= (1.0 - cfg.tail_mass) * float(kld_masses.sum()) * (1.0 - 1e-9)


def in_cells(x, y, th, cells: np.ndarray, cfg: Convergence) -> np.ndarray:
    """Boolean mask of the particles whose convergence bin is one of `cells` (K, 3)."""
    nl = n_heading_bins(cfg.bin_heading_rad)
    i = np.floor(np.asarray(x) / cfg.bin_xy_m).astype(np.int64)
    j = np.floor(np.asarray(y) / cfg.bin_xy_m).astype(np.int64)
    l = np.floor((np.asarray(th) + math.pi) * nl / (2 * math.pi)).astype(np.int64) % nl
    # One int64 key per bin; the offsets keep negative indices apart (maps span < 1e6 bins).
    def key(a, b, c):
        return ((a + 1_000_000) * 2_000_003 + (b + 1_000_000)) * nl + c
    return np.isin(key(i, j, l), key(cells[:, 0], cells[:, 1], cells[:, 2]))


def is_converged(x, y, th, weights, cfg: Convergence) -> bool:
    """The weight's core is one connected cluster of no more than cfg.max_bins bins."""
    return cells_form_one_cluster(core_cells(x, y, th, weights, cfg), cfg)


def cells_form_one_cluster(cells: np.ndarray, cfg: Convergence) -> bool:
    """`is_converged` on core cells already found (`core_cells`)."""
    if len(cells) == 0 or len(cells) > cfg.max_bins:
        return False
    return len(connected_components(cells, n_heading_bins(cfg.bin_heading_rad))) == 1
