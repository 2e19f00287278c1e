"""A built map against the truth, as a picture: where the errors are, and how large."""

from __future__ import annotations

import numpy as np

from seetree_appliance.mapping.compare import match_one_to_one, true_widths
from seetree_appliance.orchard.model import OrchardMap


def plot_comparison(built: OrchardMap, truth: OrchardMap, path: str, in_area: np.ndarray | None = None,
                    match_radius_m: float = 0.3, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    built = built.with_frame(truth.frame)
    m_t, d_t = match_one_to_one(truth.xy_m, built.xy_m, match_radius_m)
    area = np.ones(len(truth), bool) if in_area is None else np.asarray(in_area, bool)
    found = m_t >= 0
    paired = np.zeros(len(built), bool)
    paired[m_t[found]] = True
    tree_found = found & ~truth.is_post
    fig = plt.figure(figsize=(13, 6.5))
    ax = fig.add_axes([0.04, 0.08, 0.5, 0.84])
    t_xy, b_xy = truth.xy_m, built.xy_m
    ax.scatter(t_xy[:, 0], t_xy[:, 1], s=4, c="0.8", label="true object")
    err_cm = 100 * d_t[found]
    vmax = max(6.0, float(np.percentile(err_cm, 99)) if len(err_cm) else 6.0)
    sc = ax.scatter(b_xy[m_t[found], 0], b_xy[m_t[found], 1], s=5, c=err_cm, cmap="viridis", vmin=0, vmax=vmax,
                    label="built entry")
    fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.01, label="position error (cm)")
    missed = area & ~found & ~truth.is_post
    ax.scatter(t_xy[missed, 0], t_xy[missed, 1], s=40, facecolors="none", edgecolors="k",
               label=f"true tree not found ({int(missed.sum())})")
    ax.scatter(b_xy[~paired, 0], b_xy[~paired, 1], s=40, marker="x", c="r",
               label=f"spurious entry ({int((~paired).sum())})")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map frame)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title or "built map against the truth", fontsize=10)
    ax2 = fig.add_axes([0.62, 0.58, 0.35, 0.34])
    e = 100 * d_t[tree_found]
    ax2.hist(e, bins=40, color="C0")
    if len(e):
        ax2.axvline(np.median(e), color="k", ls="--", label=f"median {np.median(e):.1f} cm")
    ax2.axvline(5.0, color="r", ls=":", label="target 5 cm")
    ax2.set_xlabel("position error of found trees (cm)")
    ax2.legend(fontsize=8)
    ax3 = fig.add_axes([0.62, 0.1, 0.35, 0.34])
    w = 1000 * (built.width_m[m_t[tree_found]] - true_widths(truth)[tree_found])
    ax3.hist(np.clip(w, -15, 15), bins=60, color="C1")
    if len(w):
        ax3.axvline(np.median(w), color="k", ls="--", label=f"median {np.median(w):+.2f} mm, "
                                                           f"median |.| {np.median(np.abs(w)):.2f} mm")
    ax3.set_xlabel("width error of found trees (mm, clipped to +/-15)")
    ax3.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
