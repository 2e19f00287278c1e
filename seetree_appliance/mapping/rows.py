"""Rows from the geometry: the orchard's direction, row numbers and ids of the fused trunks.

- Direction: each trunk's nearest neighbour stands along its row (trees are closer along a
  row than across it), so the mean of the doubled nearest-neighbour angles is the row
  direction, robust to a block's aspect ratio. It is oriented as `RowAxis.fit` orients rows
  (a non-negative component along +x+y).
- Rows: the offsets across that direction are sorted and split where a gap exceeds
  `row_gap_m`; each group gets a least-squares line, every trunk goes to the nearest line
  (twice), and rows are numbered from `first_row_number`, increasing to the left of the
  direction (as `seetree map generate` numbers them).
- Ids: row * 1000 + the trunk's place along its row, counted from 1 at the row's start
  (row * 10000 + place for rows of 1000 or more), as generated maps do.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def row_direction(xy_m: np.ndarray, fallback: tuple[float, float] = (1.0, 0.0)) -> np.ndarray:
    """Unit vector along the rows."""
    xy = np.asarray(xy_m, float)
    if len(xy) < 3:
        d = np.asarray(fallback, float)
    else:
        dist, j = cKDTree(xy).query(xy, k=2)
        v = xy[j[:, 1]] - xy
        ang = np.arctan2(v[:, 1], v[:, 0])
        keep = dist[:, 1] > 1e-6
        z = np.mean(np.exp(2j * ang[keep])) if keep.any() else 0.0
        if abs(z) < 1e-9:
            d = np.asarray(fallback, float)
        else:
            half = np.angle(z) / 2
            d = np.array([np.cos(half), np.sin(half)])
    d = d / np.linalg.norm(d)
    return -d if d[0] + d[1] < 0 else d


def assign_rows(xy_m: np.ndarray, direction: np.ndarray, row_gap_m: float,
                first_row_number: int) -> tuple[np.ndarray, np.ndarray]:
    """(row number per trunk, signed offset from its row's line, m)."""
    xy = np.asarray(xy_m, float)
    if len(xy) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    normal = np.array([-direction[1], direction[0]])
    u, v = xy @ direction, xy @ normal
    order = np.argsort(v)
    cuts = np.flatnonzero(np.diff(v[order]) > row_gap_m) + 1
    group = np.zeros(len(xy), np.int64)
    for g, idx in enumerate(np.split(order, cuts)):
        group[idx] = g
    n_rows = int(group.max()) + 1
    a, b = np.zeros(n_rows), np.zeros(n_rows)
    for _ in range(2):
        for g in range(n_rows):
            m = group == g
            if m.sum() >= 3 and np.ptp(u[m]) > 1.0:
                b[g], a[g] = np.polyfit(u[m], v[m], 1)
            elif m.any():
                b[g], a[g] = 0.0, float(v[m].mean())
        resid = v[:, None] - (a[None, :] + b[None, :] * u[:, None])
        present = np.bincount(group, minlength=n_rows) > 0
        resid[:, ~present] = np.inf
        group = np.argmin(np.abs(resid), axis=1)
    used = np.unique(group)
    centre_u = float(np.median(u))
    rank = np.argsort(np.argsort(a[used] + b[used] * centre_u))  # across order at the block's middle
    number = {int(g): first_row_number + int(r) for g, r in zip(used, rank)}
    rows = np.array([number[int(g)] for g in group], np.int64)
    off = v - (a[group] + b[group] * u)
    return rows, off


def row_ids(xy_m: np.ndarray, rows: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Ids: row * 1000 (or 10000) + place along the row from 1."""
    ids = np.zeros(len(rows), np.int64)
    u = np.asarray(xy_m, float) @ direction
    counts = np.bincount(rows - rows.min()) if len(rows) else np.zeros(0, int)
    stride = 1000 if not len(counts) or counts.max() < 1000 else 10000
    for r in np.unique(rows):
        idx = np.flatnonzero(rows == r)
        ids[idx[np.argsort(u[idx])]] = int(r) * stride + np.arange(1, idx.size + 1)
    return ids
