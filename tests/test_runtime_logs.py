"""Logging setup (rotating file, journald-friendly stderr) and the one-a-second stats line."""

from __future__ import annotations

import errno
import io
import logging
import os
import re
import threading

import pytest

from seetree_appliance.errors import ConfigError
from seetree_appliance.runtime.logs import (
    JournalFormatter,
    LoggingSettings,
    StatsLine,
    format_stats_line,
    parse_stats_line,
    setup_logging,
    under_journald,
)


@pytest.fixture
def restore_root():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
            h.close()
    root.setLevel(level)


def test_settings_validation():
    s = LoggingSettings()
    assert s.level == "info" and s.backup_count == 5 and s.stats_interval_s == 1.0
    with pytest.raises(ConfigError, match=r"section \[logging\], key 'level'"):
        LoggingSettings(level="verbose")
    with pytest.raises(ConfigError, match="config file a.toml, section \\[logging\\], key 'max_file_mb'"):
        LoggingSettings.from_mapping({"max_file_mb": 0}, "a.toml")
    with pytest.raises(ConfigError, match="key 'file_name'"):
        LoggingSettings.from_mapping({"file_name": "logs/x.log"}, "a.toml")


def test_rotating_file_keeps_backup_count_files(tmp_path, restore_root):
    s = LoggingSettings(directory=str(tmp_path / "log"), max_file_mb=0.002, backup_count=3, console="off")
    handle = setup_logging(s)
    log = logging.getLogger("seetree.test")
    for k in range(400):
        log.info("line %d %s", k, "x" * 40)
    handle.close()
    names = sorted(p.name for p in (tmp_path / "log").iterdir())
    assert names == ["seetree.log", "seetree.log.1", "seetree.log.2", "seetree.log.3"]
    for p in (tmp_path / "log").iterdir():
        assert p.stat().st_size <= 0.002 * (1 << 20) + 200
    last = (tmp_path / "log" / "seetree.log").read_text().splitlines()[-1]
    assert re.match(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z INFO seetree\.test \[MainThread\]: line 399 x+$", last)


def test_setup_is_idempotent_and_survives_an_unwritable_directory(tmp_path, restore_root):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    err = io.StringIO()
    handle = setup_logging(LoggingSettings(directory=str(blocker / "log"), console="plain"), stream=err)
    assert handle.log_path is None and "cannot write it" in handle.file_error
    assert "logging.directory" in err.getvalue()
    handle2 = setup_logging(LoggingSettings(directory="", console="plain"), stream=err)
    ours = [h for h in logging.getLogger().handlers if getattr(h, "_seetree_handler", False)]
    assert ours == handle2.handlers and len(ours) == 1  # the first setup's handlers were replaced
    handle2.close()


def test_a_failing_disk_loses_lines_without_a_traceback_and_keeps_the_file(tmp_path, restore_root):
    err = io.StringIO()
    handle = setup_logging(LoggingSettings(directory=str(tmp_path), console="off"), stream=err)
    log = logging.getLogger("seetree.test")
    for k in range(3):
        log.warning("before %d", k)
    before = handle.log_path.read_bytes()
    handle.inject_disk_fault(errno.ENOSPC)
    for k in range(200):
        log.warning("during %d %s", k, "x" * 60)
    handle.inject_disk_fault(None)
    log.warning("after")
    lost = handle.file_write_errors
    handle.close()
    text = handle.log_path.read_bytes()
    assert text.startswith(before) and text.decode().splitlines()[-1].endswith("after")
    assert 150 <= lost <= 200  # the lines the disk could not take (what a buffer held may come through)
    notes = err.getvalue().splitlines()
    assert len(notes) == 2 and "cannot write (No space left on device [ENOSPC])" in notes[0]
    assert "writable again" in notes[1] and "Traceback" not in err.getvalue()


def test_console_format_plain_and_under_journald(tmp_path, restore_root):
    plain = io.StringIO()
    handle = setup_logging(LoggingSettings(directory="", console="auto"), stream=plain, env={})
    assert handle.console == "plain"
    logging.getLogger("seetree.x").warning("hello")
    handle.close()
    assert re.match(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d WARNING seetree\.x: hello$", plain.getvalue().strip())

    # systemd sets JOURNAL_STREAM to stderr's "device:inode"
    with open(tmp_path / "journal", "w+") as stream:
        st = os.fstat(stream.fileno())
        env = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        assert under_journald(stream, env)
        assert not under_journald(stream, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
        assert not under_journald(stream, {"JOURNAL_STREAM": "garbage"})
        handle = setup_logging(LoggingSettings(directory="", console="auto", level="debug"), stream=stream, env=env)
        assert handle.console == "journald"
        log = logging.getLogger("seetree.y")
        log.debug("d")
        log.info("i")
        log.warning("w")
        log.error("e")
        handle.close()
        stream.seek(0)
        assert stream.read().splitlines() == ["<7>seetree.y: d", "<6>seetree.y: i", "<4>seetree.y: w",
                                              "<3>seetree.y: e"]


def test_journal_formatter_prefixes_every_line_of_a_traceback():
    try:
        raise ValueError("boom")
    except ValueError:
        import sys

        record = logging.LogRecord("seetree", logging.ERROR, __file__, 1, "failed", None, sys.exc_info())
    lines = JournalFormatter().format(record).splitlines()
    assert lines[0] == "<3>seetree: failed" and len(lines) > 2 and all(line.startswith("<3>") for line in lines)


def test_stats_line_format_and_parse():
    values = {"state": "converged", "fix": 4, "sd_m": 0.0812345678, "age_s": None, "ok": True,
              "message": 'disk full: "x" = 1', "recorder": {"state": "recording", "dropped": {"rgbd": 3, "gnss": 0}},
              "gaps": [1.5, 2.0], "nan": float("nan")}
    line = format_stats_line(values)
    assert line.startswith("stats state=converged fix=4 sd_m=0.0812346 age_s=- ok=true ")
    assert "recorder.state=recording recorder.dropped.rgbd=3 recorder.dropped.gnss=0" in line
    assert "\n" not in line
    back = parse_stats_line(line)
    assert back["message"] == 'disk full: "x" = 1' and back["recorder.dropped.rgbd"] == "3"
    assert back["gaps"] == "1.5,2" and back["nan"] == "nan" and back["age_s"] == "-"
    assert list(back) == ["state", "fix", "sd_m", "age_s", "ok", "message", "recorder.state",
                          "recorder.dropped.rgbd", "recorder.dropped.gnss", "gaps", "nan"]
    with pytest.raises(ValueError):
        parse_stats_line("hello world")


class ListHandler(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_stats_line_thread_logs_on_schedule_survives_a_failing_source_and_stops():
    log = logging.getLogger("seetree.stats.test")
    log.propagate = False
    log.setLevel(logging.INFO)
    handler = ListHandler()
    log.addHandler(handler)
    calls = {"n": 0}
    enough = threading.Event()

    def source():
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("sensor table busy")
        if calls["n"] >= 4:
            enough.set()
        return {"n": calls["n"], "state": "ok"}

    stats = StatsLine(source, interval_s=0.02, logger=log).start()
    assert enough.wait(5)
    assert stats.stop(1.0) and stats.stop()
    log.removeHandler(handler)
    assert handler.lines[0] == "stats n=1 state=ok"
    assert handler.lines[1] == "stats source failed: RuntimeError: sensor table busy"
    assert handler.lines[2] == "stats n=3 state=ok"
    assert stats.lines >= 3
    with pytest.raises(ValueError):
        StatsLine(source, interval_s=0)
