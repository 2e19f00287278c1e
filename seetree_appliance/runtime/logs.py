"""Logging for the appliance process: a rotating file, stderr (journald under systemd), a stats line.

    handle = setup_logging(LoggingSettings(directory="/var/log/seetree"))
    stats = StatsLine(lambda: {"fix": 4, "recorder": recorder.stats()}).start()   # one line a second
    ...
    stats.stop(); handle.close()

- File: `RotatingFileHandler` in `directory` (`max_file_mb` per file, `backup_count` old files:
  seetree.log, seetree.log.1, ...), UTC timestamps with milliseconds, the thread name.
  A directory that cannot be written does not stop the appliance: the file log is off and
  `handle.file_error` (and a warning on stderr) says why. A write that fails later (disk full,
  read-only, quota) loses that line only: no traceback, one line on stderr when it starts and
  one when the file can be written again (with the count of lines lost), and what the file
  already holds stays as it is. `handle.inject_disk_fault(errno.ENOSPC)` makes the file's
  writes fail so, until `inject_disk_fault(None)` (the fault suite).
- stderr: under systemd (`JOURNAL_STREAM` names stderr's device:inode, as systemd sets it) each
  line starts with a syslog priority prefix `<3>`..`<7>` that journald turns into the entry's
  priority, and carries no timestamp (journald adds its own). Elsewhere: timestamp, level, logger.
- The stats line: `stats key=value key=value ...`, one a second from a callable returning a dict;
  nested dicts are flattened with dots (`recorder.dropped.rgbd=0`), None is `-`, strings with
  spaces are JSON-quoted. `parse_stats_line` reads it back.
"""

from __future__ import annotations

import errno
import io
import json
import logging
import logging.handlers
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError

_key = tomlschema.key
SETTINGS_SOURCE = "<LoggingSettings>"
LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}
FILE_FORMAT = "%(asctime)s.%(msecs)03dZ %(levelname)s %(name)s [%(threadName)s]: %(message)s"
PLAIN_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
JOURNAL_FORMAT = "%(name)s: %(message)s"
DATE_FORMAT = "%Y-%m-%dT%H:%M:%S"
_OURS = "_seetree_handler"  # attribute marking the handlers setup_logging installed


@dataclass(frozen=True)
class LoggingSettings:
    """[logging] The text log: a rotating file, stderr/journald, and the stats line."""

    level: str = _key("info", choices=tuple(LEVELS), doc="lowest level logged")
    directory: str = _key("/var/log/seetree", doc="rotating log files go here; empty = no log file")
    file_name: str = _key("seetree.log", doc="name of the current log file")
    max_file_mb: float = _key(10.0, unit="MiB", lo=0.001, hi=4096.0, doc="rotate the file at this size")
    backup_count: int = _key(5, lo=0, hi=1000, doc="rotated files kept (seetree.log.1 ...)")
    console: str = _key("auto", choices=("auto", "journald", "plain", "off"),
                        doc="stderr format: auto = journald under systemd (JOURNAL_STREAM), else plain")
    stats_interval_s: float = _key(1.0, unit="s", lo=0.05, hi=3600.0, doc="one stats line this often")

    def __post_init__(self) -> None:
        specs = tomlschema.Schema(_Root, {"logging": LoggingSettings}).specs("logging")
        for name, spec in specs.items():
            object.__setattr__(self, name, tomlschema.check_value(spec, getattr(self, name), SETTINGS_SOURCE))

    def check(self, source: str = SETTINGS_SOURCE) -> LoggingSettings:
        if self.directory and (not self.file_name.strip() or "/" in self.file_name):
            raise ConfigError(source, f"must be a plain file name (got {self.file_name!r})", section="logging",
                              key="file_name")
        return self

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "<dict>") -> LoggingSettings:
        schema = tomlschema.Schema(_Root, {"logging": cls})
        return schema.from_mapping({"logging": dict(values)}, source).logging.check(source)


@dataclass(frozen=True)
class _Root:
    logging: LoggingSettings = None  # type: ignore[assignment]


# -- formatters ------------------------------------------------------------------------------------
class JournalFormatter(logging.Formatter):
    """`<priority>logger: message`, no timestamp: journald reads the prefix as the entry's priority."""

    PRIORITY = ((logging.CRITICAL, 2), (logging.ERROR, 3), (logging.WARNING, 4), (logging.INFO, 6))

    def __init__(self) -> None:
        super().__init__(JOURNAL_FORMAT)

    def format(self, record: logging.LogRecord) -> str:
        prio = next((p for level, p in self.PRIORITY if record.levelno >= level), 7)
        text = super().format(record)
        # a traceback stays one journal entry per line, each with the same priority
        return "\n".join(f"<{prio}>{line}" for line in text.splitlines() or [""])


def _utc_formatter(fmt: str) -> logging.Formatter:
    f = logging.Formatter(fmt, DATE_FORMAT)
    f.converter = time.gmtime
    return f


def under_journald(stream: TextIO, env: Mapping[str, str] | None = None) -> bool:
    """True when `stream` is the journal stream systemd connected (JOURNAL_STREAM = "dev:inode")."""
    env = os.environ if env is None else env
    value = env.get("JOURNAL_STREAM", "")
    if not value:
        return False
    try:
        dev, ino = (int(x) for x in value.split(":"))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError, TypeError):
        return False
    return st.st_dev == dev and st.st_ino == ino


# -- the file handler ------------------------------------------------------------------------------
class _FaultableFile(io.FileIO):
    """The log file at the OS boundary: its writes fail with the injected errno, as a full disk's do."""

    fault: int | None = None

    def write(self, b) -> int:
        code = self.fault
        if code is not None:
            raise OSError(code, os.strerror(code), self.name)
        return super().write(b)


class SafeRotatingFileHandler(logging.handlers.RotatingFileHandler):
    """A RotatingFileHandler that survives a failing disk: a line it cannot write is counted and
    lost (logging's default prints a traceback per line to stderr), the file keeps what it had,
    and writing resumes when the disk works again."""

    def __init__(self, *args, stderr: TextIO | None = None, **kwargs) -> None:
        self.fault: int | None = None
        self.write_errors = 0  # lines not written, in all
        self.last_write_error = ""
        self._failing = 0  # lines lost in the current failure, 0 while the file is fine
        self._stderr = stderr
        super().__init__(*args, **kwargs)

    def _open(self):
        raw = _FaultableFile(self.baseFilename, "a")
        raw.fault = self.fault
        return io.TextIOWrapper(io.BufferedWriter(raw), encoding=self.encoding or "utf-8", errors=self.errors)

    def inject_disk_fault(self, code: int | None) -> None:
        self.fault = code
        stream = self.stream
        raw = getattr(getattr(stream, "buffer", None), "raw", None)
        if isinstance(raw, _FaultableFile):
            raw.fault = code

    def emit(self, record: logging.LogRecord) -> None:
        super().emit(record)
        if self._failing and self.stream is not None:
            try:
                self.stream.flush()
            except OSError:
                return
            self._say(f"log file {self.baseFilename}: writable again; {self._failing} line(s) were lost")
            self._failing = 0

    def handleError(self, record: logging.LogRecord) -> None:
        exc = sys.exc_info()[1]
        if not isinstance(exc, OSError):
            super().handleError(record)  # a formatting bug: logging's own report
            return
        self.write_errors += 1
        self._failing += 1
        text = exc.strerror or str(exc)
        if exc.errno is not None:
            text += f" [{errno.errorcode.get(exc.errno, exc.errno)}]"
        if self._failing == 1:
            self._say(f"log file {self.baseFilename}: cannot write ({text}); lines are lost until it can "
                      f"(stderr and the journal go on)")
        self.last_write_error = text

    def _say(self, line: str) -> None:
        stream = self._stderr if self._stderr is not None else sys.stderr
        try:
            stream.write(f"seetree: {line}\n")
            stream.flush()
        except (OSError, ValueError):  # stderr gone too: nothing more to do
            pass


# -- setup -----------------------------------------------------------------------------------------
@dataclass
class LoggingHandle:
    """What setup_logging installed; `close()` removes it again (tests, re-configuration)."""

    handlers: list[logging.Handler]
    log_path: Path | None
    console: str  # "journald", "plain" or "off"
    file_error: str = ""

    @property
    def file_handler(self) -> SafeRotatingFileHandler | None:
        return next((h for h in self.handlers if isinstance(h, SafeRotatingFileHandler)), None)

    @property
    def file_write_errors(self) -> int:
        """Lines the log file could not take (a failing disk), since setup."""
        h = self.file_handler
        return h.write_errors if h is not None else 0

    def inject_disk_fault(self, code: int | None) -> None:
        """Fault injection: the log file's writes fail with errno `code` until None."""
        h = self.file_handler
        if h is not None:
            h.inject_disk_fault(code)

    def close(self) -> None:
        root = logging.getLogger()
        for h in self.handlers:
            root.removeHandler(h)
            h.close()
        self.handlers = []


def setup_logging(settings: LoggingSettings | None = None, *, stream: TextIO | None = None,
                  env: Mapping[str, str] | None = None) -> LoggingHandle:
    """Install the file and console handlers on the root logger (replacing ones installed before)."""
    settings = (settings or LoggingSettings()).check()
    stream = sys.stderr if stream is None else stream
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, _OURS, False):
            root.removeHandler(h)
            h.close()
    root.setLevel(LEVELS[settings.level])
    handlers: list[logging.Handler] = []

    console = settings.console
    if console == "auto":
        console = "journald" if under_journald(stream, env) else "plain"
    if console != "off":
        ch = logging.StreamHandler(stream)
        ch.setFormatter(JournalFormatter() if console == "journald" else _utc_formatter(PLAIN_FORMAT))
        handlers.append(ch)

    log_path = None
    file_error = ""
    if settings.directory:
        path = Path(settings.directory) / settings.file_name
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fh = SafeRotatingFileHandler(path, maxBytes=max(1, int(settings.max_file_mb * (1 << 20))),
                                         backupCount=settings.backup_count, encoding="utf-8", stderr=stream)
        except OSError as exc:
            file_error = (f"log file {path}: cannot write it ({exc.strerror or exc}); logging to stderr only. "
                          f"Give the service user write access or set logging.directory")
        else:
            fh.setFormatter(_utc_formatter(FILE_FORMAT))
            handlers.append(fh)
            log_path = path
    for h in handlers:
        setattr(h, _OURS, True)
        root.addHandler(h)
    if file_error:
        logging.getLogger("seetree").warning("%s", file_error)
    return LoggingHandle(handlers, log_path, console, file_error)


# -- the stats line --------------------------------------------------------------------------------
def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.extend(_flatten(v, name + "."))
        else:
            out.append((name, v))
    return out


def format_value(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return format_value(",".join(format_value(x) for x in v))
    s = str(v)
    if not s or any(c.isspace() or c in '"=\\' for c in s) or s == "-":
        return json.dumps(s, ensure_ascii=False)
    return s


def format_stats_line(values: Mapping[str, Any], prefix: str = "stats") -> str:
    """`prefix key=value ...`; nested dicts flattened with dots; keys keep their order."""
    parts = [f"{k.replace(' ', '_')}={format_value(v)}" for k, v in _flatten(values)]
    return " ".join([prefix, *parts]) if prefix else " ".join(parts)


def parse_stats_line(line: str, prefix: str = "stats") -> dict[str, str]:
    """The key=value pairs of a stats line as strings (quoted values unquoted); for tools and tests."""
    text = line.strip()
    start = text.find(prefix + " ") if prefix else 0
    if prefix and start < 0:
        raise ValueError(f"not a stats line (no {prefix!r}): {line!r}")
    text = text[start + len(prefix) + 1:] if prefix else text
    out: dict[str, str] = {}
    i = 0
    dec = json.JSONDecoder()
    while i < len(text):
        while i < len(text) and text[i] == " ":
            i += 1
        if i >= len(text):
            break
        eq = text.index("=", i)
        key = text[i:eq]
        i = eq + 1
        if i < len(text) and text[i] == '"':
            value, end = dec.raw_decode(text, i)
            i = end
        else:
            end = text.find(" ", i)
            end = len(text) if end < 0 else end
            value, i = text[i:end], end
        out[key] = value
    return out


class StatsLine:
    """Logs `format_stats_line(source())` every `interval_s` from a background thread.

    The schedule does not drift (the k-th line is due at start + k * interval_s); `stop()`
    returns within about `timeout_s`. A source that raises is logged (once per distinct error)
    and asked again at the next tick.
    """

    def __init__(self, source: Callable[[], Mapping[str, Any]], *, interval_s: float = 1.0,
                 logger: logging.Logger | None = None, level: int = logging.INFO, prefix: str = "stats",
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (interval_s > 0 and math.isfinite(interval_s)):
            raise ValueError(f"stats interval must be > 0 s (got {interval_s!r})")
        self.source = source
        self.interval_s = float(interval_s)
        self.logger = logger or logging.getLogger("seetree.stats")
        self.level = level
        self.prefix = prefix
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_error = ""
        self.lines = 0

    def emit(self) -> str | None:
        """Log one line now; the line, or None when the source failed."""
        try:
            values = self.source()
            line = format_stats_line(values, self.prefix)
        except Exception as exc:  # noqa: BLE001 -- a broken stats source must not stop the line
            message = f"stats source failed: {type(exc).__name__}: {exc}"
            if message != self._last_error:
                self.logger.warning("%s", message)
                self._last_error = message
            return None
        self._last_error = ""
        self.logger.log(self.level, "%s", line)
        self.lines += 1
        return line

    def start(self) -> StatsLine:
        if self._thread is not None:
            raise RuntimeError("stats line already started")
        self._thread = threading.Thread(target=self._run, name="stats-line", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = self._clock()
        k = 1
        while not self._stop.wait(max(0.0, t0 + k * self.interval_s - self._clock())):
            self.emit()
            now = self._clock()
            k = max(k + 1, int((now - t0) / self.interval_s) + 1)  # skip ticks missed while blocked

    def stop(self, timeout_s: float = 1.0) -> bool:
        """Idempotent; True when the thread has ended."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            return not self._thread.is_alive()
        return True
