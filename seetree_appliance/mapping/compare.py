"""A built map against the truth: trees found, spurious entries, position and width errors.

Built entries and true objects (trees and posts) are paired one to one, nearest pairs first,
within `match_radius_m` (0.3 m: under a third of the tree spacing). Then:

- **found**: the true trees *in the driven area* (`coverage.view_counts`, when the drive is
  known; otherwise every true tree) that have a built entry;
- **spurious**: built entries paired with no true object, over all built entries (a trunk
  mapped twice counts once as found and once as spurious);
- **position error**: the distance of each found tree to its entry; **width error**: the
  entry's width minus the true tree's `ground_truth_width_m` (its `width_m` when the truth map
  has none); medians of their absolute values, and the mean (the bias);
- **class**: found trees mapped as posts and true posts mapped as trees.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from seetree_appliance.orchard.model import OrchardMap


def match_one_to_one(a_xy: np.ndarray, b_xy: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(index into b per a, -1 when unpaired; distance per a, inf when unpaired): nearest pairs first."""
    match = np.full(len(a_xy), -1, np.int64)
    dist = np.full(len(a_xy), np.inf)
    if len(a_xy) == 0 or len(b_xy) == 0:
        return match, dist
    pairs = cKDTree(a_xy).sparse_distance_matrix(cKDTree(b_xy), radius_m, output_type="ndarray")
    if len(pairs) == 0:
        return match, dist
    order = np.argsort(pairs["v"], kind="stable")
    used_b = np.zeros(len(b_xy), bool)
    for i, j, d in zip(pairs["i"][order], pairs["j"][order], pairs["v"][order]):
        if match[i] < 0 and not used_b[j]:
            match[i], dist[i] = j, d
            used_b[j] = True
    return match, dist


def true_widths(truth: OrchardMap) -> np.ndarray:
    return np.array([o.ground_truth_width_m if o.ground_truth_width_m is not None else o.width_m
                     for o in truth.objects], float)


def compare_maps(built: OrchardMap, truth: OrchardMap, in_area: np.ndarray | None = None,
                 match_radius_m: float = 0.3) -> dict:
    """The figures above as a plain dict (JSON-serialisable)."""
    built = built.with_frame(truth.frame)  # same metres: lon/lat are the common ground
    b_xy, t_xy = built.xy_m, truth.xy_m
    m_t, d_t = match_one_to_one(t_xy, b_xy, match_radius_m)  # per true object
    area = np.ones(len(truth), bool) if in_area is None else np.asarray(in_area, bool)
    tree = ~truth.is_post
    found = (m_t >= 0) & tree & area
    paired_built = np.zeros(len(built), bool)
    paired_built[m_t[m_t >= 0]] = True
    err = d_t[found]
    w_err = built.width_m[m_t[found]] - true_widths(truth)[found]
    posts_area = truth.is_post & area
    posts_found = (m_t >= 0) & posts_area
    n_trees = int((tree & area).sum())
    review = np.array([bool(o.extra.get("review", False)) for o in built.objects], bool)
    bias = (b_xy[m_t[found]] - t_xy[found]).mean(axis=0) if found.any() else np.array([np.nan, np.nan])
    p_err = built.width_m[m_t[posts_found]] - true_widths(truth)[posts_found]

    def q(values, p):
        return float(np.percentile(values, p)) if len(values) else None

    return {
        "match_radius_m": match_radius_m,
        "area": "every true tree" if in_area is None else "driven past",
        "trees_in_area": n_trees,
        "trees_found": int(found.sum()),
        "found_fraction": float(found.sum() / n_trees) if n_trees else None,
        "posts_in_area": int(posts_area.sum()),
        "posts_found": int(posts_found.sum()),
        "entries": len(built),
        "spurious": int((~paired_built).sum()),
        "spurious_fraction": float((~paired_built).mean()) if len(built) else None,
        "position_error_median_m": q(err, 50),
        "position_error_p90_m": q(err, 90),
        "position_error_max_m": float(err.max()) if len(err) else None,
        "width_error_median_abs_m": q(np.abs(w_err), 50),
        "width_error_mean_m": float(w_err.mean()) if len(w_err) else None,
        "width_error_p90_abs_m": q(np.abs(w_err), 90),
        "position_bias_east_north_m": [float(bias[0]), float(bias[1])],
        "post_width_error_median_m": q(p_err, 50),
        "trees_mapped_as_posts": int((built.is_post[m_t[found]]).sum()),
        "posts_mapped_as_trees": int((~built.is_post[m_t[posts_found]]).sum()),
        "entries_flagged_for_review": int(review.sum()),
        "spurious_flagged_for_review": int((review & ~paired_built).sum()),
        "review_reasons": review_reason_counts(built),
        "missed_tree_ids": [int(i) for i in truth.ids[tree & area & (m_t < 0)]],
        "spurious_entry_ids": [int(i) for i in built.ids[~paired_built]],
    }


def review_reason_counts(m: OrchardMap) -> dict[str, int]:
    """Flagged entries per kind of reason (the reason's text with its numbers left out)."""
    import re

    counts: dict[str, int] = {}
    for o in m.objects:
        if o.extra.get("review"):
            for part in str(o.extra.get("review_reason", "")).split("; "):
                key = re.sub(r"[-+]?\d+(\.\d+)?", "N", part).strip()
                if key:
                    counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def format_comparison(c: dict) -> str:
    def mm(v):
        return "-" if v is None else f"{1000 * v:.1f} mm"

    def cm(v):
        return "-" if v is None else f"{100 * v:.1f} cm"

    frac = lambda v: "-" if v is None else f"{100 * v:.2f} %"  # noqa: E731
    return "\n".join([
        f"trees found   {c['trees_found']} of {c['trees_in_area']} "
        f"{'in the driven area' if c['area'] == 'driven past' else 'true trees'} ({frac(c['found_fraction'])})",
        f"posts found   {c['posts_found']} of {c['posts_in_area']}; "
        f"trees mapped as posts {c['trees_mapped_as_posts']}, "
        f"posts mapped as trees {c['posts_mapped_as_trees']}",
        f"spurious      {c['spurious']} of {c['entries']} entries ({frac(c['spurious_fraction'])}); "
        f"{c['spurious_flagged_for_review']} of them flagged for review",
        f"position      median {cm(c['position_error_median_m'])}, p90 {cm(c['position_error_p90_m'])}, "
        f"max {cm(c['position_error_max_m'])} (found trees)",
        f"              mean error {cm(c['position_bias_east_north_m'][0])} east, "
        f"{cm(c['position_bias_east_north_m'][1])} north",
        f"width         median |error| {mm(c['width_error_median_abs_m'])}, mean {mm(c['width_error_mean_m'])}, "
        f"p90 |error| {mm(c['width_error_p90_abs_m'])} (found trees); posts: median error "
        f"{mm(c['post_width_error_median_m'])}",
        f"review        {c['entries_flagged_for_review']} entries flagged"
        + "".join(f"\n                {n:5d}  {why}" for why, n in c["review_reasons"].items())])
