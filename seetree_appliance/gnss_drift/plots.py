"""The drift study's figures, after the paper's: one run's offsets over time, their rate of change,
and box plots across runs (docs/images/gnss-drift-*.png)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from seetree_appliance.gnss_drift.analysis import vehicle_offsets
from seetree_appliance.gnss_drift.study import DriftReport, Run, truth_at

NAMES = ("gnss-drift-offset.png", "gnss-drift-rate.png", "gnss-drift-boxplots.png")
COLOURS = {"axial": "tab:blue", "transverse": "tab:orange", "euclidean": "k"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _truth_series(truth: dict | None, run: Run):
    got = truth_at(truth, run.t_s) if truth else None
    if got is None:
        return None
    ax, tr, eu = vehicle_offsets(got[0], np.zeros_like(got[0]), got[1])
    return run.t_s - run.t_s[0], {"axial": ax, "transverse": tr, "euclidean": eu}


def write_plots(report: DriftReport, directory: str | Path, run_index: int | None = None,
                truth: dict | None = None) -> list[Path]:
    """The three PNGs into `directory`; the offset and rate figures show run `run_index`
    (1-based; None: the longest run). `truth`: a simulated drive's truth, drawn dashed."""
    plt = _pyplot()
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    runs = report.runs
    run = max(runs, key=lambda r: r.duration_s) if run_index is None else runs[run_index - 1]
    s = run.summary()
    t = run.t_s - run.t_s[0]
    written = []

    fig, ax = plt.subplots(figsize=(9, 4.2))
    for name in ("axial", "transverse", "euclidean"):
        ax.plot(t, getattr(run, f"{name}_m"), color=COLOURS[name], lw=1.2,
                label=f"{name} (mean {s[f'{name}_mean_m']:+.2f} m)")
    ts = _truth_series(truth, run)
    if ts is not None:
        for name, v in ts[1].items():
            ax.plot(ts[0], v, color=COLOURS[name], lw=0.8, ls="--")
        ax.plot([], [], color="grey", ls="--", lw=0.8, label="simulated truth")
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.set_xlabel("time since the start of the run (s)")
    ax.set_ylabel("offset, uncorrected - expected (m)")
    ax.set_title(f"run {run.index}: offsets of the uncorrected receiver ({run.duration_s:.0f} s; axial + forward, "
                 f"transverse + left)", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    written.append(_save(fig, out / NAMES[0], plt))

    r = run.rates()
    fig, ax = plt.subplots(figsize=(9, 3.6))
    ax.plot(r["t_s"] - run.t_s[0], r["euclidean_mps"], color="k", lw=0.6)
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.axhline(s["euclidean_slope_mps"], color="tab:red", lw=1.0, ls="--",
               label=f"least-squares trend {s['euclidean_slope_mps']:+.4f} m/s "
                     f"({s['euclidean_slope_m_per_min']:+.3f} m/min)")
    ax.set_xlabel("time since the start of the run (s)")
    ax.set_ylabel("rate of change of the\nEuclidean offset (m/s)")
    ax.set_title(f"run {run.index}: rate of change between consecutive fixes (median |rate| "
                 f"{s['rate_abs_median_mps']:.3f} m/s)", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    written.append(_save(fig, out / NAMES[1], plt))

    labels = [str(x.index) for x in runs]
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    for a, (name, unit) in zip(axes, (("axial", "m"), ("transverse", "m"), ("euclidean", "m"))):
        a.boxplot([getattr(x, f"{name}_m") for x in runs], tick_labels=labels, showfliers=False)
        a.set_ylabel(f"{name} offset ({unit})")
        a.axhline(0.0, color="grey", lw=0.5)
    axes[3].boxplot([x.rates()["euclidean_mps"] for x in runs], tick_labels=labels, showfliers=False)
    axes[3].axhline(0.0, color="grey", lw=0.5)
    axes[3].set_ylabel("rate of change of the\nEuclidean offset (m/s)")
    axes[3].set_xlabel("run")
    fig.suptitle("offsets of the uncorrected receiver per run (boxes: quartiles, whiskers: 1.5 IQR)", fontsize=10)
    fig.tight_layout()
    written.append(_save(fig, out / NAMES[2], plt))
    return written


def _save(fig, path: Path, plt) -> Path:
    try:
        fig.savefig(path, dpi=90)
    finally:
        plt.close(fig)
    return path
