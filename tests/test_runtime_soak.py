"""`seetree soak-report LOG`: memory, queues and latency of a long run, read from its stats lines."""

from __future__ import annotations

import logging

import pytest

from seetree_appliance.cli import main
from seetree_appliance.errors import DataError
from seetree_appliance.runtime.logs import LoggingSettings, format_stats_line, setup_logging
from seetree_appliance.runtime.soak import plot_soak, soak_report


def _line(t_s: int, **values) -> str:
    """A stats line as the file log writes it (format checked against the real handler below)."""
    hh, rest = divmod(t_s, 3600)
    mm, ss = divmod(rest, 60)
    return f"2026-12-13T{10 + hh:02d}:{mm:02d}:{ss:02d}.250Z INFO seetree.stats [stats-line]: " + \
        format_stats_line(values)


def _values(k: int, rss_mb: float) -> dict:
    return {"state": "converged", "frames": 15 * k, "rss_mb": rss_mb, "camera_queue": k % 2, "imu_queue": 10 + k % 7,
            "observations_queue": 1, "pending_samples": 40, "latency_ms": 60.0 + k % 30}


def test_the_real_file_log_writes_lines_the_report_reads(tmp_path):
    handle = setup_logging(LoggingSettings(directory=str(tmp_path), console="off"))
    try:
        for k in range(3):
            logging.getLogger("seetree.stats").info(format_stats_line(_values(k, 500.0 + k)))
    finally:
        handle.close()
    report = soak_report(tmp_path / "seetree.log")
    assert report.lines == 3 and list(report.rss_mb) == [500.0, 501.0, 502.0] and report.state_end == "converged"


def test_flat_memory_bounded_queues_and_only_the_last_run(tmp_path):
    log = tmp_path / "seetree.log"
    old_run = [_line(k, **_values(k, 900.0)) for k in range(100)]  # a previous run: not this soak
    lines = [_line(1000 + k, **_values(k, 480.0 + (k % 10) * 0.5)) for k in range(1200)]
    log.write_text("\n".join(old_run + ["2026-12-13T10:16:40.000Z INFO seetree.runtime: appliance started"] + lines)
                   + "\n")
    s = soak_report(log).summary()
    assert s["stats_lines"] == 1200 and s["duration_s"] == pytest.approx(1199.0)
    assert s["rss_mb_max"] <= 484.5 and s["rss_change_pct_max"] < 1.0
    assert s["queues_max"]["imu_queue"] == 16 and s["queues_max"]["camera_queue"] == 1
    assert s["slowest_frame_per_second_ms_p95"] == pytest.approx(88.0, abs=1.0)
    out = tmp_path / "soak.png"
    assert main(["soak-report", str(log), "--plot", str(out)]) == 0 and out.stat().st_size > 10_000


def test_a_leak_shows_and_a_log_without_stats_is_a_clear_error(tmp_path):
    log = tmp_path / "seetree.log"
    log.write_text("\n".join(_line(k, **_values(k, 480.0 + k * 0.1)) for k in range(1200)) + "\n")
    report = soak_report(log)
    s = report.summary()
    assert s["rss_change_pct_max"] > 20.0 and s["rss_mb_median_second_half"] > s["rss_mb_median_first_half"] + 50
    plot_soak(report, tmp_path / "leak.png")
    empty = tmp_path / "empty.log"
    empty.write_text("2026-12-13T10:00:00.000Z INFO seetree.runtime: appliance started\n")
    with pytest.raises(DataError, match="0 stats line"):
        soak_report(empty)
    with pytest.raises(DataError, match="cannot read"):
        soak_report(tmp_path / "missing.log")
