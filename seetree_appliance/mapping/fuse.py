"""World-projected detections -> one fused trunk each: association, fusion, class, review flags.

Association is a mean shift with a flat kernel of `cluster_radius_m` (0.15 m) over every
detection of the drive at once: each detection moves to the mean of the detections within the
radius of it until nothing moves, and the detections that end on one point are one trunk.
Trees stand a metre apart and a trunk's detections scatter by a few centimetres, from one side
of the row or the other, so the kernel finds them without knowing how many trunks there are.
A frame sees a trunk once: a second detection of the same frame in a cluster (a split mask)
is left out, and so is any detection farther than `gate_m` from the fused position.

Fusion weighs each detection by the inverse of its variance (RTK fix SD, heading SD times the
distance from the antenna, and the camera's own error growing with range), twice, the second
time without the detections more than 4 SD (or `gate_m`) away. The width is the
confidence-weighted mean of the widths within 8 mm of their densest group (a weighted kernel
density, 5 mm bandwidth), minus the pipeline's known bias ([mapping] width_bias_m): a trunk
partly hidden by leaves from one side of the row measures narrow from there. A trunk is a post when the score-weighted
share of its detections classed as posts reaches `post_vote_frac`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from seetree_appliance.mapping.settings import MappingSettings

MIN_WIDTH_M = 0.005  # a fused width is never reported below this (the map refuses <= 0)
WIDTH_KERNEL_M = 0.005  # bandwidth of the width density (the pipeline's per-frame noise is ~2 mm)
WIDTH_WINDOW_M = 0.008  # widths this close to the densest group make the fused width


@dataclass(frozen=True)
class Detections:
    """Every detection of a drive, world frame, flat arrays of one length."""

    xy_m: np.ndarray  # (N, 2) map frame
    sd_m: np.ndarray  # per-axis position SD of the detection
    width_m: np.ndarray
    confidence: np.ndarray
    score: np.ndarray
    is_post: np.ndarray
    frame: np.ndarray  # global frame index
    view_xy: np.ndarray  # (N, 2) unit vector from the trunk to the camera

    def __len__(self) -> int:
        return int(self.width_m.size)

    @classmethod
    def concat(cls, parts: list["Detections"]) -> "Detections":
        if not parts:
            z = np.zeros(0)
            return cls(np.zeros((0, 2)), z, z, z, z, np.zeros(0, bool), np.zeros(0, np.int64), np.zeros((0, 2)))
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("xy_m", "sd_m", "width_m", "confidence", "score", "is_post", "frame", "view_xy")))


@dataclass(frozen=True)
class Trunks:
    """Fused trunks, flat arrays of one length (K)."""

    xy_m: np.ndarray  # (K, 2)
    position_sd_m: np.ndarray  # per-axis SD of the detections about the fused position
    position_se_m: np.ndarray  # per-axis standard error of the fused position
    width_m: np.ndarray
    width_sd_m: np.ndarray  # SD of the widths kept
    width_se_m: np.ndarray
    observations: np.ndarray  # detections kept
    sides: np.ndarray  # 1: seen from one side of the row only, 2: from both
    post_fraction: np.ndarray
    is_post: np.ndarray
    members: tuple[np.ndarray, ...]  # indices into the Detections, per trunk
    width_outliers: np.ndarray | None = None  # weight share of the widths left out of the fused width

    def __len__(self) -> int:
        return int(self.width_m.size)

    def take(self, keep: np.ndarray) -> "Trunks":
        idx = np.flatnonzero(keep) if keep.dtype == bool else np.asarray(keep)
        arrays = {f: getattr(self, f)[idx] for f in ("xy_m", "position_sd_m", "position_se_m", "width_m",
                                                       "width_sd_m", "width_se_m", "observations", "sides",
                                                       "post_fraction", "is_post", "width_outliers")}
        return Trunks(**arrays, members=tuple(self.members[i] for i in idx))


@dataclass(frozen=True)
class FuseStats:
    detections: int
    clusters: int
    dropped_same_frame: int
    dropped_outliers: int
    dropped_few: int  # clusters with fewer than min_observations


def mean_shift_labels(points: np.ndarray, radius_m: float, max_iter: int = 30) -> np.ndarray:
    """Cluster label per point: flat-kernel mean shift, then modes closer than radius/2 joined."""
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64)
    tree = cKDTree(points)
    modes = points.copy()
    active = np.ones(n, bool)
    for _ in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        nbrs = tree.query_ball_point(modes[idx], radius_m)
        counts = np.fromiter((len(a) for a in nbrs), np.int64, idx.size)
        flat = np.fromiter((j for a in nbrs for j in a), np.int64, int(counts.sum()))
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        has = counts > 0
        sums = np.add.reduceat(points[flat], starts[has], axis=0) if has.any() else np.zeros((0, 2))
        new = modes[idx].copy()
        new[has] = sums / counts[has, None]
        moved = np.hypot(*(new - modes[idx]).T)
        modes[idx] = new
        active[idx[moved < 1e-5]] = False
    pairs = cKDTree(modes).query_pairs(radius_m / 2, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    _, labels = connected_components(graph, directed=False)
    return labels.astype(np.int64)


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cw = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _fuse_one(det: Detections, idx: np.ndarray, settings: MappingSettings):
    xy, sd = det.xy_m[idx], det.sd_m[idx]
    w = 1.0 / np.maximum(sd, 1e-3) ** 2
    keep = np.ones(idx.size, bool)
    centre = np.median(xy, axis=0)
    for _ in range(2):
        centre = (w[keep, None] * xy[keep]).sum(axis=0) / w[keep].sum()
        r = np.hypot(*(xy - centre).T)
        spread = 1.4826 * np.median(r[keep]) / 1.1774 if keep.sum() >= 3 else 0.0  # Rayleigh median -> SD
        limit = np.minimum(settings.gate_m, 4.0 * np.maximum(sd, spread))
        new_keep = r <= limit
        if new_keep.sum() == 0:
            break
        keep = new_keep
    centre = (w[keep, None] * xy[keep]).sum(axis=0) / w[keep].sum()
    n = int(keep.sum())
    r2 = ((xy[keep] - centre) ** 2).sum(axis=1)
    pos_sd = float(np.sqrt(r2.sum() / (2 * max(n - 1, 1)))) if n >= 2 else float(sd[keep][0])
    pos_se = float(max(1.0 / np.sqrt(w[keep].sum()), pos_sd / np.sqrt(n)))
    # Width: confidence-weighted, around the densest group of widths. A trunk partly hidden by
    # leaves from one side measures narrow there, often in most of that side's frames, so a
    # median can land between the groups; the densest group is the unhidden view.
    wv, ww = det.width_m[idx][keep], np.maximum(det.confidence[idx][keep], 0.05)
    dens = (ww[None, :] * np.exp(-0.5 * ((wv[:, None] - wv[None, :]) / WIDTH_KERNEL_M) ** 2)).sum(axis=1)
    mode = wv[int(np.argmax(dens))]
    for _ in range(3):
        ok = np.abs(wv - mode) <= WIDTH_WINDOW_M
        mode = float((ww[ok] * wv[ok]).sum() / ww[ok].sum())
    ok = np.abs(wv - mode) <= WIDTH_WINDOW_M
    width = mode
    width_outliers = float(ww[~ok].sum() / ww.sum())
    if ok.sum() >= 2:
        width_sd = float(np.sqrt((ww[ok] * (wv[ok] - width) ** 2).sum() / ww[ok].sum() * ok.sum() / (ok.sum() - 1)))
    else:
        width_sd = float("nan")
    width_se = width_sd / np.sqrt(ok.sum()) if ok.sum() >= 2 else float("nan")
    sc = np.maximum(det.score[idx][keep], 1e-3)
    post_fraction = float((sc * det.is_post[idx][keep]).sum() / sc.sum())
    views = det.view_xy[idx][keep]
    sides = 2 if np.min(views @ views[0]) < -0.5 else 1
    return centre, pos_sd, pos_se, width - settings.width_bias_m, width_sd, width_se, n, sides, post_fraction, \
        width_outliers, idx[keep], int(idx.size - n)


def fuse_detections(det: Detections, settings: MappingSettings) -> tuple[Trunks, FuseStats]:
    labels = mean_shift_labels(det.xy_m, settings.cluster_radius_m)
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    groups = np.split(order, bounds) if len(order) else []
    rows = []
    same_frame = outliers = few = 0
    for idx in groups:
        if idx.size > 1:  # one detection per frame: the one nearest the cluster's median
            med = np.median(det.xy_m[idx], axis=0)
            d = np.hypot(*(det.xy_m[idx] - med).T)
            pick = np.lexsort((d, det.frame[idx]))
            first = np.concatenate([[True], np.diff(det.frame[idx][pick]) != 0])
            same_frame += int((~first).sum())
            idx = idx[pick][first]
        if idx.size < settings.min_observations:
            few += 1
            continue
        res = _fuse_one(det, idx, settings)
        outliers += res[-1]
        if res[6] < settings.min_observations:
            few += 1
            continue
        rows.append(res[:-1])
    stats = FuseStats(len(det), len(groups), same_frame, outliers, few)
    if not rows:
        z = np.zeros(0)
        return Trunks(np.zeros((0, 2)), z, z, z, z, z, np.zeros(0, np.int64), np.zeros(0, np.int64), z,
                      np.zeros(0, bool), (), z), stats
    cols = list(zip(*rows))
    width = np.maximum(np.array(cols[3], float), MIN_WIDTH_M)
    post_fraction = np.array(cols[8], float)
    trunks = Trunks(np.array(cols[0], float).reshape(-1, 2), np.array(cols[1], float), np.array(cols[2], float),
                    width, np.array(cols[4], float), np.array(cols[5], float), np.array(cols[6], np.int64),
                    np.array(cols[7], np.int64), post_fraction, post_fraction >= settings.post_vote_frac,
                    tuple(cols[10]), np.array(cols[9], float))
    return trunks, stats


def review_reasons(trunks: Trunks, settings: MappingSettings, off_row_m: np.ndarray | None = None,
                   row_gap_m: float | None = None) -> list[list[str]]:
    """Why each trunk should be looked at (empty: it need not be)."""
    out: list[list[str]] = [[] for _ in range(len(trunks))]
    near = np.full(len(trunks), np.inf)
    if len(trunks) >= 2:
        d, _ = cKDTree(trunks.xy_m).query(trunks.xy_m, k=2)
        near = d[:, 1]
    for i in range(len(trunks)):
        r = out[i]
        n = int(trunks.observations[i])
        if n < settings.review_min_observations:
            r.append(f"seen {n} times")
        if trunks.position_sd_m[i] > settings.review_position_sd_m:
            r.append(f"positions spread {100 * trunks.position_sd_m[i]:.1f} cm")
        wsd = trunks.width_sd_m[i]
        if np.isfinite(wsd) and wsd > settings.review_width_sd_m:
            r.append(f"widths spread {1000 * wsd:.0f} mm")
        if trunks.width_outliers is not None and trunks.width_outliers[i] > 0.3:
            r.append(f"{100 * trunks.width_outliers[i]:.0f}% of the widths disagree (partly hidden?)")
        if trunks.sides[i] < 2:
            r.append("seen from one side only")
        pf = trunks.post_fraction[i]
        if 0.2 < pf < 0.8:
            r.append(f"tree or post? {100 * pf:.0f}% of detections say post")
        if near[i] < settings.gate_m:  # a duplicate, or two trunks grown together
            r.append(f"another trunk {100 * near[i]:.0f} cm away")
        if off_row_m is not None and row_gap_m is not None and abs(off_row_m[i]) > 0.5 * row_gap_m:
            r.append(f"{abs(off_row_m[i]):.2f} m off its row line")
    return out
