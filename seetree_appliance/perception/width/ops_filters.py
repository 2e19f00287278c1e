"""Steps 7-8: drop objects cut by the side borders, and objects in the wrong part of the image."""

from __future__ import annotations

import numpy as np

from seetree_appliance.perception.width.candidate import Candidate, Frame, OpOutput, split_kept
from seetree_appliance.perception.width.params import EdgeFilterParams, PositionFilterParams


def edge_zone_px(width_px: int, params: EdgeFilterParams) -> int:
    """Columns in each edge zone (the original's int() truncation)."""
    return int(params.edge_fraction * width_px)


def fraction_in_edges(c: Candidate, width_px: int, zone_px: int) -> float:
    """Share of the mask's pixels in columns [0, zone) and [W − zone, W), both together."""
    if zone_px == 0:
        return 0.0
    r0, r1, c0, c1 = c.bbox
    inside = 0
    if c0 < zone_px:
        inside += int(np.count_nonzero(c.mask[r0:r1, c0:min(c1, zone_px)]))
    if c1 > width_px - zone_px:
        inside += int(np.count_nonzero(c.mask[r0:r1, max(c0, width_px - zone_px):c1]))
    return inside / c.area_px


def edge_filter(frame: Frame, candidates: tuple[Candidate, ...], params: EdgeFilterParams) -> OpOutput:
    """Step 7: an object with more than `max_fraction_in_edge` of its mask in the edge zones is
    only partly in view, so its width and centre would be cut short."""
    zone = edge_zone_px(frame.width_px, params)
    fractions = {c.index: fraction_in_edges(c, frame.width_px, zone) for c in candidates}
    reasons = {i: f"{100 * f:.0f}% of the mask lies in the {zone}-px edge zones > max_fraction_in_edge "
                  f"{100 * params.max_fraction_in_edge:.0f}%"
               for i, f in fractions.items() if f > params.max_fraction_in_edge}
    kept, removed = split_kept(candidates, reasons)
    return OpOutput(kept, removed, {"fraction_in_edge": fractions})


def position_limits_px(height_px: int, params: PositionFilterParams) -> tuple[int, int]:
    """(max distance of the mask's bottom from the image bottom, max distance of its top from
    the image top), both exclusive, in rows."""
    return int(params.bottom_fraction * height_px), int(params.top_fraction * height_px)


def position_filter(frame: Frame, candidates: tuple[Candidate, ...], params: PositionFilterParams) -> OpOutput:
    """Step 8: keep a mask that reaches into the lower part of the image and starts in the
    upper part; this drops canopy blobs high in the frame and low stubs (grass, sprinklers).

    Distances count rows between the mask and the border: a mask touching the bottom row is
    0 from the bottom (fix: the original counted H − b, so 1).
    """
    h = frame.height_px
    max_bottom, max_top = position_limits_px(h, params)
    from_top = {c.index: float(c.bbox[0]) for c in candidates}
    from_bottom = {c.index: float(h - c.bbox[1]) for c in candidates}  # bbox[1] is the last row + 1
    reasons: dict[int, str] = {}
    for c in candidates:
        problems = []
        if from_bottom[c.index] >= max_bottom:
            problems.append(f"its bottom is {from_bottom[c.index]:.0f} rows above the image bottom (limit < {max_bottom})")
        if from_top[c.index] >= max_top:
            problems.append(f"its top is {from_top[c.index]:.0f} rows below the image top (limit < {max_top})")
        if problems:
            reasons[c.index] = "; ".join(problems)
    kept, removed = split_kept(candidates, reasons)
    return OpOutput(kept, removed, {"rows_from_top": from_top, "rows_from_bottom": from_bottom})
