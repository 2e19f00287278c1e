"""Letterboxing: fit a frame into the model input keeping its aspect ratio, and back.

The frame is resized by one factor (the smaller of the two that fit), centred, and the rest
is padded with grey 114, the way Ultralytics trains and exports. `Letterbox` keeps the exact
per-axis scale of the resized part (rounding can make the two differ slightly) and its
integer offset, so boxes and masks map back without drift.

Coordinates are continuous pixel coordinates: pixel (u, v) covers [u, u+1) x [v, v+1), so its
centre is (u + 0.5, v + 0.5). A box (x1, y1, x2, y2) uses the same convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PAD_GREY = 114


@dataclass(frozen=True)
class Letterbox:
    """Where the original frame sits inside the model input."""

    image_size_px: tuple[int, int]  # original (height, width)
    input_size_px: tuple[int, int]  # model input (height, width)
    scale_x: float  # input pixels per original pixel, horizontally
    scale_y: float
    pad_left_px: int
    pad_top_px: int

    @classmethod
    def fit(cls, image_size_px: tuple[int, int], input_size_px: tuple[int, int]) -> Letterbox:
        (h, w), (in_h, in_w) = image_size_px, input_size_px
        ratio = min(in_h / h, in_w / w)
        new_w, new_h = max(1, round(w * ratio)), max(1, round(h * ratio))
        # Ultralytics' rounding: an odd padding puts the extra pixel on the right/bottom
        pad_left = round((in_w - new_w) / 2 - 0.1)
        pad_top = round((in_h - new_h) / 2 - 0.1)
        return cls((h, w), (in_h, in_w), new_w / w, new_h / h, pad_left, pad_top)

    @property
    def resized_size_px(self) -> tuple[int, int]:
        h, w = self.image_size_px
        return round(h * self.scale_y), round(w * self.scale_x)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The letterboxed frame, same dtype and channels, `input_size_px` large."""
        new_h, new_w = self.resized_size_px
        if (new_h, new_w) != image.shape[:2]:
            image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        in_h, in_w = self.input_size_px
        out = np.full((in_h, in_w) + image.shape[2:], PAD_GREY, dtype=image.dtype)
        out[self.pad_top_px:self.pad_top_px + new_h, self.pad_left_px:self.pad_left_px + new_w] = image
        return out

    def boxes_to_image(self, boxes_xyxy: np.ndarray) -> np.ndarray:
        """Boxes in input pixels -> boxes in original pixels, clipped to the frame."""
        h, w = self.image_size_px
        out = np.empty_like(boxes_xyxy, dtype=np.float64)
        out[:, [0, 2]] = (boxes_xyxy[:, [0, 2]] - self.pad_left_px) / self.scale_x
        out[:, [1, 3]] = (boxes_xyxy[:, [1, 3]] - self.pad_top_px) / self.scale_y
        out[:, [0, 2]] = out[:, [0, 2]].clip(0.0, w)
        out[:, [1, 3]] = out[:, [1, 3]].clip(0.0, h)
        return out

    def map_to_image(self, grid: np.ndarray, region_px: tuple[int, int, int, int] | None = None,
                     interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """A map over the model input (any resolution, e.g. 1/4 for YOLO prototypes) resampled
        onto the original frame in one step, so the padding is cut away without a second blur.

        `grid` is (gh, gw) or (gh, gw, k) float32 covering the whole input. `region_px`
        (u0, v0, u1, v1), end exclusive, limits the output to part of the frame (a box), which
        is much cheaper than a full frame per detection. Returns (v1-v0, u1-u0[, k]).
        """
        h, w = self.image_size_px
        u0, v0, u1, v1 = region_px if region_px is not None else (0, 0, w, h)
        gh, gw = grid.shape[:2]
        in_h, in_w = self.input_size_px
        sx, sy = gw / in_w, gh / in_h  # grid cells per input pixel
        # original pixel centre (u + 0.5) -> input (u + 0.5) * scale + pad -> grid cell index
        ax, ay = self.scale_x * sx, self.scale_y * sy
        matrix = np.array([
            [ax, 0.0, (0.5 * self.scale_x + self.pad_left_px) * sx - 0.5 + ax * u0],
            [0.0, ay, (0.5 * self.scale_y + self.pad_top_px) * sy - 0.5 + ay * v0],
        ])
        size = (u1 - u0, v1 - v0)
        flags = interpolation | cv2.WARP_INVERSE_MAP
        if grid.ndim == 2:
            return cv2.warpAffine(grid, matrix, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
        # four channels at a time: what every OpenCV build's warpAffine accepts
        chunks = [cv2.warpAffine(np.ascontiguousarray(grid[..., k:k + 4]), matrix, size, flags=flags,
                                 borderMode=cv2.BORDER_REPLICATE) for k in range(0, grid.shape[2], 4)]
        return np.concatenate([c.reshape(size[1], size[0], -1) for c in chunks], axis=2)

    def box_region_px(self, box_xyxy: np.ndarray) -> tuple[int, int, int, int]:
        """The pixels whose centres lie in a box (original pixels): (u0, v0, u1, v1), end exclusive."""
        h, w = self.image_size_px
        x1, y1, x2, y2 = (float(c) for c in box_xyxy)
        u0, v0 = int(np.ceil(x1 - 0.5)), int(np.ceil(y1 - 0.5))
        u1, v1 = int(np.ceil(x2 - 0.5)), int(np.ceil(y2 - 0.5))
        return max(0, u0), max(0, v0), min(w, max(u1, u0)), min(h, max(v1, v0))
