"""Reading colour and depth images from disk for the offline tools (`seetree perceive`,
`seetree width-analysis`), with errors that name the file.

Colour files are read as RGB uint8 (PNG or JPEG); depth files must be 16-bit single-channel
PNGs in the camera's depth unit (millimetres for the D435), aligned to colour, as the
original's datasets and the simulator's export store them.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from seetree_appliance.errors import DataError


def _must_exist(path: Path, what: str) -> None:
    if not path.is_file():
        raise DataError(f"{what} {path}: no such file. Check the path.")


def read_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) RGB uint8."""
    path = Path(path)
    _must_exist(path, "colour image")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise DataError(f"colour image {path}: not a readable image (truncated or not PNG/JPEG). "
                        "Re-export the frame.")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_depth(path: str | Path, expect_hw: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) uint16 in the camera's depth unit; `expect_hw` checks alignment with the colour."""
    path = Path(path)
    _must_exist(path, "depth image")
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.size == 0:
        raise DataError(f"depth image {path}: not a readable image (truncated or not PNG). Re-export the frame.")
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise DataError(f"depth image {path}: {depth.dtype} with shape {depth.shape}, but depth must be a "
                        "16-bit single-channel PNG (millimetres). A colourised depth preview cannot be used.")
    if expect_hw is not None and depth.shape != tuple(expect_hw):
        raise DataError(f"depth image {path}: {depth.shape[1]}x{depth.shape[0]} px, but its colour image is "
                        f"{expect_hw[1]}x{expect_hw[0]} px. Depth must be aligned to colour (same size).")
    return depth
