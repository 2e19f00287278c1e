"""Disk faults on the running appliance (issue #8): full, read-only, over quota.

Each is injected at the OS boundary of the live appliance's three writers at once: the
recorder (`Recorder.inject_disk_fault`: every segment open, write and fsync fails with the
errno, and a full disk reports no free space), the pose checkpoint
(`Checkpointer.inject_disk_fault`) and the log file (`LoggingHandle.inject_disk_fault`, at the
file object's writes). We run as root, so a chmod cannot make a directory read-only, and the
suite mounts nothing: the errors are what those system calls return on such a disk.

"Nothing lost" means nothing already written is lost or damaged, and writing resumes when the
disk comes back:

- every segment closed before the fault is still there, byte for byte;
- the segment open at the fault keeps every message it held on disk before the fault (it is
  abandoned as a .part when a write fails and closed into a .mcap once writing works again);
- the recorder records again within RESUME_LIMIT_S of the fault's end;
- the checkpoint on disk is the one from before the fault or a newer valid one, no temporary
  file is left, and checkpoints are written again after the fault;
- the log file still starts with everything it held before, and takes lines again.

What could not be written meanwhile (recorded messages by kind, checkpoint writes, log lines)
is counted and reported in the result's detail.
"""

from __future__ import annotations

import errno
import hashlib
import time
from pathlib import Path
from typing import Any

from seetree_appliance.selftest.common import FaultContext, LiveScenario, wait_for

HOLD_S = 5.5  # longer than the checkpoint's 5 s interval: a checkpoint write is due during the fault
RESUME_LIMIT_S = 15.0  # the recorder retries after 2 s, then 4 s (its backoff), once the disk is back
CHECKPOINT_LIMIT_S = 10.0  # a checkpoint at most every 5 s, and not again for 5 s after a failed one


def _sha(path: Path, size: int | None = None) -> str:
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read() if size is None else fh.read(size)).hexdigest()


def _messages(path: Path) -> set[tuple[str, int, int]]:
    """(topic, log time, sequence) of every complete message a segment holds on disk."""
    from mcap.records import Channel, Message

    from seetree_appliance.runtime.recording_reader import SegmentReport, scan_records

    topics: dict[int, str] = {}
    out: set[tuple[str, int, int]] = set()
    records = scan_records(path, SegmentReport(path))
    try:
        for rec in records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                out.add((topics.get(rec.channel_id, "?"), rec.log_time, rec.sequence))
    finally:
        records.close()
    return out


def _snapshot(ctx: FaultContext) -> dict[str, Any]:
    """What is on disk now: closed segments (digest), the open one (its messages), the checkpoint
    and the log file (size and digest)."""
    from seetree_appliance.runtime.recording_reader import list_segments

    app = ctx.app
    snap: dict[str, Any] = {"closed": {}, "open": {}}
    for seg in list_segments(app.recorder.directory):
        if seg.partial:
            snap["open"][seg.seq] = (seg.path, _messages(seg.path))
        else:
            snap["closed"][seg.path.name] = _sha(seg.path)
    cp = Path(app.owner.supervision.checkpointer.path)
    snap["checkpoint"] = cp.read_bytes() if cp.exists() else None
    log = ctx.logs.log_path if ctx.logs is not None else None
    if log is not None and log.exists():
        size = log.stat().st_size
        snap["log"] = (log, size, _sha(log, size))
    return snap


def _counts(ctx: FaultContext) -> dict[str, Any]:
    app = ctx.app
    st = app.recorder.stats()
    cp = app.owner.supervision.checkpointer
    return {"dropped": dict(st["dropped_degraded"]), "rec_errors": st["errors"], "cp_errors": cp.errors,
            "cp_writes": cp.writes, "log_lost": ctx.logs.file_write_errors if ctx.logs is not None else 0}


def _set_fault(ctx: FaultContext, code: int | None) -> None:
    app = ctx.app
    app.recorder.inject_disk_fault(code)
    app.owner.supervision.checkpointer.inject_disk_fault(code)
    if ctx.logs is not None:
        ctx.logs.inject_disk_fault(code)


def _inject(code: int):
    def inject(ctx: FaultContext) -> None:
        app = ctx.app
        if app.recorder is None or app.owner.supervision.checkpointer is None:
            ctx.state["setup"] = "the appliance records nothing or keeps no checkpoint: nothing to test"
            return
        app.recorder.flush(timeout_s=5.0)  # what was queued before is on disk: the baseline
        ctx.state.update(before=_snapshot(ctx), counts0=_counts(ctx), t_inject=time.monotonic())
        _set_fault(ctx, code)

    return inject


def _lift(ctx: FaultContext) -> None:
    if ctx.app.recorder is not None:
        _set_fault(ctx, None)
    ctx.state["t_lift"] = time.monotonic()
    log = ctx.logs.log_path if ctx.logs is not None else None
    ctx.state["log_size_at_lift"] = log.stat().st_size if log is not None and log.exists() else 0


def _verdict(ctx: FaultContext) -> str | None:
    from seetree_appliance.runtime.checkpoint import OK, read_checkpoint
    from seetree_appliance.runtime.recording_reader import list_segments

    if "setup" in ctx.state:
        ctx.state["data_lost"] = False
        return ctx.state["setup"]
    app, st = ctx.app, ctx.state
    cp = app.owner.supervision.checkpointer
    c0 = st["counts0"]
    log = ctx.logs.log_path if ctx.logs is not None else None

    def recording() -> bool:
        return app.recorder.state == "recording" and app.recorder.stats()["messages"]["status"] > 0

    def resumed() -> bool:
        log_ok = log is None or (log.exists() and log.stat().st_size > st["log_size_at_lift"])
        return recording() and cp.writes > c0["cp_writes"] and log_ok

    wait_for(resumed, max(RESUME_LIMIT_S, CHECKPOINT_LIMIT_S), ctx.stop)
    app.recorder.flush(timeout_s=5.0)
    c1 = _counts(ctx)
    lost: list[str] = []  # what was already written and is gone or damaged (data lost)
    problems: list[str] = []  # what else went wrong (not survived)
    before = st["before"]
    segments = {s.path.name: s for s in list_segments(app.recorder.directory)}
    for name, digest in before["closed"].items():
        if name not in segments:
            lost.append(f"closed segment {name} is gone")
        elif _sha(segments[name].path) != digest:
            lost.append(f"closed segment {name} changed")
    by_seq = {s.seq: s for s in segments.values()}
    for seq, (path, held) in before["open"].items():
        now = by_seq.get(seq)
        if now is None:
            lost.append(f"the segment open at the fault ({path.name}) is gone")
            continue
        missing = held - _messages(now.path)
        if missing:
            lost.append(f"{len(missing)} of the {len(held)} messages {path.name} held before the fault are gone")
    if c1["rec_errors"] == c0["rec_errors"]:
        problems.append("the fault never reached the recorder (no write failed)")
    if not recording():
        problems.append(f"the recorder does not record again within {RESUME_LIMIT_S:g} s: "
                        f"{app.recorder.stats()['message']}")
    cp_path = Path(cp.path)
    if before["checkpoint"] is not None:
        now_bytes = cp_path.read_bytes() if cp_path.exists() else None
        if now_bytes is None:
            lost.append("the checkpoint is gone")
        elif now_bytes != before["checkpoint"]:
            got = read_checkpoint(cp_path, app.map, 1e9)
            if got.reason != OK:
                lost.append(f"the checkpoint was damaged ({got.reason}: {got.detail})")
    # A temporary file may be a write in flight (the filter loop checkpoints meanwhile): only one
    # still there after a later write has completed is left over.
    left = sorted(p.name for p in cp_path.parent.glob(f".{cp_path.name}.*.tmp"))
    if left:
        writes = cp.writes
        wait_for(lambda: cp.writes > writes, CHECKPOINT_LIMIT_S, ctx.stop)
        left = sorted(name for name in left if (cp_path.parent / name).exists())
    if left:
        problems.append(f"temporary checkpoint files left: {', '.join(left)}")
    if c1["cp_errors"] == c0["cp_errors"]:
        problems.append("no checkpoint write failed during the fault (was one due?)")
    if c1["cp_writes"] == c0["cp_writes"]:
        problems.append(f"no checkpoint written within {CHECKPOINT_LIMIT_S:g} s of the fault's end")
    if "log" in before:
        path, size, digest = before["log"]
        if not path.exists() or path.stat().st_size < size or _sha(path, size) != digest:
            lost.append("the log file lost or changed lines written before the fault")
        elif path.stat().st_size <= st["log_size_at_lift"]:
            problems.append("the log file takes no lines after the fault")
    dropped = {k: c1["dropped"][k] - c0["dropped"][k] for k in c1["dropped"] if c1["dropped"][k] > c0["dropped"][k]}
    ctx.state["data_lost"] = bool(lost)
    ctx.state["note"] = (f"not recorded while the disk failed: {dropped.get('rgbd', 0)} camera frames and "
                         f"{sum(v for k, v in dropped.items() if k != 'rgbd')} other messages "
                         f"({', '.join(f'{k} {v}' for k, v in sorted(dropped.items())) or 'none'}); "
                         f"{c1['cp_errors'] - c0['cp_errors']} checkpoint writes failed; "
                         f"up to {c1['log_lost'] - c0['log_lost']} log lines lost"
                         + (f"; LOST: {'; '.join(lost)}" if lost else ""))
    return "; ".join(problems) or None


def _scenario(name: str, code: int, what: str) -> LiveScenario:
    return LiveScenario(name, f"{what} for {HOLD_S:g} s: the recorder, the checkpoint and the log file get "
                        f"{errno.errorcode[code]}", HOLD_S, _inject(code), _lift, _verdict, category="disk")


SCENARIOS: dict[str, LiveScenario] = {s.name: s for s in (
    _scenario("disk_full", errno.ENOSPC, "the disk full"),
    _scenario("disk_read_only", errno.EROFS, "the file system read-only"),
    _scenario("disk_quota", errno.EDQUOT, "the user's disk quota reached"),
)}
