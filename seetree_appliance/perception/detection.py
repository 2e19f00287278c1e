"""One segmented trunk or post in a camera frame, in that frame's pixels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)  # eq=False: a dataclass __eq__ cannot compare mask arrays
class Detection:
    """A detection after the class map; everything in original-frame pixels.

    Boxes use continuous pixel coordinates (pixel (u, v) covers [u, u+1) x [v, v+1)). The
    mask holds the pixels whose centres lie in the box and whose mask probability is
    above 0.5; it can be empty for a box thinner than a pixel.
    """

    class_name: str  # "trunk" or "post"
    class_id: int  # the model's own class id
    score: float  # 0..1: YOLO class score, or mean class probability over a component
    box_xyxy_px: tuple[float, float, float, float]  # x1, y1, x2, y2
    mask: np.ndarray  # bool (height, width) of the frame, read-only

    def __post_init__(self) -> None:
        self.mask.flags.writeable = False

    @property
    def mask_area_px(self) -> int:
        return int(np.count_nonzero(self.mask))


def make_detection(class_name: str, class_id: int, score: float, box_xyxy_px: np.ndarray,
                   mask: np.ndarray) -> Detection:
    box = tuple(float(c) for c in box_xyxy_px)
    return Detection(class_name, int(class_id), float(score), box, mask)  # type: ignore[arg-type]
