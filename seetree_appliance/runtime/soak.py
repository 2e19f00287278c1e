"""Resource use of a long run, from the appliance's own log: its once-a-second stats lines.

    report = soak_report("out/logs/seetree.log")    # every stats line of the newest run in the log
    report.rss_mb, report.queues, report.latency_ms
    plot_soak(report, "docs/img/soak.png")          # resident memory, queues and latency over time

`seetree run` logs `stats ... rss_mb=... camera_queue=... latency_ms=...` every second
(runtime/logs.py, Appliance.stats_line), so a soak needs no extra instrumentation: run the
appliance as long as wanted, then read its log. Memory is judged after a warm-up (the model,
the numba kernels and the first segments settle in the first minute).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from seetree_appliance.errors import DataError

WARMUP_S = 60.0
_TIME = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(?:\.\d+)?)Z?")
QUEUE_KEYS = ("camera_queue", "gnss_queue", "imu_queue", "wheel_queue", "observations_queue", "pending_samples")


@dataclass
class SoakReport:
    path: str
    lines: int
    duration_s: float
    t_s: np.ndarray  # seconds since the run's first stats line
    rss_mb: np.ndarray
    latency_ms: np.ndarray  # the slowest frame of each second (NaN before the first)
    queues: dict[str, np.ndarray] = field(default_factory=dict)
    frames: int = 0
    state_end: str = ""

    def summary(self, warmup_s: float = WARMUP_S) -> dict[str, Any]:
        warm = self.t_s >= min(warmup_s, self.duration_s / 2)
        rss = self.rss_mb[warm]
        base = float(rss[0])
        lat = self.latency_ms[np.isfinite(self.latency_ms)]
        half = len(rss) // 2
        return {
            "log": self.path, "stats_lines": self.lines, "duration_s": round(self.duration_s, 1),
            "frames": self.frames, "state_at_end": self.state_end,
            "rss_mb_after_warmup": round(base, 1), "rss_mb_end": round(float(rss[-1]), 1),
            "rss_mb_max": round(float(rss.max()), 1), "rss_mb_min": round(float(rss.min()), 1),
            "rss_change_pct_max": round(float(np.abs(rss - base).max() / base * 100.0), 2),
            # a leak shows as a later half above the first: compare their medians
            "rss_mb_median_first_half": round(float(np.median(rss[:half])), 1) if half else None,
            "rss_mb_median_second_half": round(float(np.median(rss[half:])), 1) if half else None,
            "queues_max": {k: int(v.max()) for k, v in self.queues.items() if v.size},
            "queues_end": {k: int(v[-1]) for k, v in self.queues.items() if v.size},
            "slowest_frame_per_second_ms_p95": round(float(np.percentile(lat, 95)), 1) if lat.size else None,
        }


def _num(value: str | None) -> float:
    try:
        return float(value) if value not in (None, "-", "") else float("nan")
    except ValueError:
        return float("nan")


def soak_report(log_path: str | Path) -> SoakReport:
    """The stats lines of the LAST run in a log file and its rotated predecessors (a run starts
    where `frames` drops back)."""
    from datetime import datetime

    from seetree_appliance.runtime.logs import parse_stats_line

    path = Path(log_path)
    # The rotated files first (seetree.log.5 ... seetree.log.1: oldest first), then the current one.
    rotated = sorted((p for p in path.parent.glob(path.name + ".*") if p.suffix[1:].isdigit()),
                     key=lambda p: -int(p.suffix[1:]))
    try:
        text = "\n".join(p.read_text(encoding="utf-8", errors="replace") for p in [*rotated, path])
    except OSError as exc:
        raise DataError(f"log {path}: cannot read it ({exc.strerror or exc}).") from None
    rows: list[tuple[float, dict[str, str]]] = []
    for line in text.splitlines():
        at = line.find(": stats ")  # after the logger's "seetree.stats [stats-line]" prefix
        if at < 0 or "seetree.stats" not in line[:at]:
            continue
        m = _TIME.match(line)
        try:
            values = parse_stats_line(line[at + 2:])
        except ValueError:
            continue
        if m is None:
            continue
        t = datetime.fromisoformat(m.group(1)).timestamp()
        if rows and _num(values.get("frames")) < _num(rows[-1][1].get("frames")):
            rows = []  # a new run (the appliance restarted): keep the newest
        rows.append((t, values))
    if len(rows) < 2:
        raise DataError(f"log {path}: {len(rows)} stats line(s) from `seetree run`; a soak report needs a run of "
                        f"at least a few seconds with logging.directory set.")
    t0 = rows[0][0]
    t = np.array([r[0] - t0 for r in rows])
    col = lambda key: np.array([_num(r[1].get(key)) for r in rows])  # noqa: E731
    queues = {k: col(k) for k in QUEUE_KEYS if k in rows[-1][1]}
    return SoakReport(str(path), len(rows), float(t[-1]), t, col("rss_mb"), col("latency_ms"),
                      {k: np.nan_to_num(v).astype(int) for k, v in queues.items()},
                      int(_num(rows[-1][1].get("frames"))), rows[-1][1].get("state", ""))


def plot_soak(report: SoakReport, png_path: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    minutes = report.t_s / 60.0
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    s = report.summary()
    axes[0].plot(minutes, report.rss_mb, color="tab:blue")
    base = s["rss_mb_after_warmup"]
    axes[0].axhspan(base * 0.9, base * 1.1, color="tab:green", alpha=0.12, label="±10 % of the value after warm-up")
    axes[0].set_ylabel("resident memory (MiB)")
    axes[0].legend(loc="lower right")
    for k, v in report.queues.items():
        axes[1].plot(minutes, v, label=k.replace("_queue", "").replace("_", " "))
    axes[1].set_ylabel("queue length (items)")
    if report.queues:
        axes[1].legend(loc="upper right", ncol=3, fontsize=8)
    axes[2].plot(minutes, report.latency_ms, color="tab:red", lw=0.8)
    axes[2].axhline(100.0, color="k", ls="--", lw=0.8, label="100 ms")
    axes[2].set_ylabel("slowest frame each second (ms)")
    axes[2].set_xlabel("minutes since start")
    axes[2].legend(loc="upper right")
    fig.suptitle(title or f"soak: {report.duration_s / 60:.1f} min, {report.frames} frames")
    fig.tight_layout()
    out = Path(png_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
