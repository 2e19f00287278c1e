"""Cheap deterministic noise for the renderer's kernels: no state, same result on every run.

Per-pixel randomness (depth noise, holes, dither) is one 32-bit integer hash of the pixel and
the frame seed. Smooth textures are value noise read from a fixed 256 x 256 lattice table
(`NOISE_TABLE`), offset per seed: a table read is several times cheaper than hashing the four
lattice corners, which is what keeps a frame under the 33 ms budget.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_M32 = 0xFFFFFFFF
TABLE_SIZE = 256
NOISE_TABLE = np.random.default_rng(20261213).random((TABLE_SIZE, TABLE_SIZE)).astype(np.float32)
NOISE_TABLE.setflags(write=False)


@njit(cache=True, inline="always")
def hash01(a: int, b: int, seed: int) -> float:
    """Uniform in [0, 1) from a lowbias32 hash of (a, b, seed)."""
    h = (a * 0x27D4EB2D + b * 0x165667B1 + seed * 0x9E3779B1) & _M32
    h ^= h >> 16
    h = (h * 0x7FEB352D) & _M32
    h ^= h >> 15
    h = (h * 0x846CA68B) & _M32
    h ^= h >> 16
    return h * (1.0 / 4294967296.0)


@njit(cache=True, inline="always")
def gauss(a: int, b: int, seed: int) -> float:
    """Approximately standard normal: the sum of four table values (Irwin-Hall, n = 4)."""
    h = int(hash01(a, b, seed) * 4294967296.0)
    s = (h & 255) + ((h >> 8) & 255) + ((h >> 16) & 255) + ((h >> 24) & 255)
    return (s / 255.0 - 2.0) * 1.7320508


@njit(cache=True, inline="always")
def value_noise(tab, x: float, y: float, seed: int) -> float:
    """Smooth lattice noise in [0, 1) with unit feature size (period 256 lattice units)."""
    fx0 = math.floor(x)
    fy0 = math.floor(y)
    tx = x - fx0
    ty = y - fy0
    i = (int(fx0) + seed * 57) & 255
    j = (int(fy0) + seed * 131) & 255
    i1 = (i + 1) & 255
    j1 = (j + 1) & 255
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    top = tab[j, i] + (tab[j, i1] - tab[j, i]) * tx
    bottom = tab[j1, i] + (tab[j1, i1] - tab[j1, i]) * tx
    return top + (bottom - top) * ty


@njit(cache=True, inline="always")
def fbm2(tab, x: float, y: float, seed: int) -> float:
    """Two octaves of value noise, in [0, 1)."""
    return 0.65 * value_noise(tab, x, y, seed) + 0.35 * value_noise(tab, 2.03 * x + 17.1, 2.03 * y + 5.3, seed + 1)
