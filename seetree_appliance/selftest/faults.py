"""Fault injection against the running appliance on its simulated devices (issue #8).

    results = run_fault_suite(["camera_unplug", "gnss_jump"])     # or None: every scenario
    [r.as_dict() for r in results]   # {"scenario", "survived", "localization_kept", "data_lost", "recovery_s", ...}

The live scenarios (`LiveScenario`, selftest/common.py) share one appliance: the laptop config
on the long serpentine drive, free ports, a temporary recording directory, and its log file
set up as `seetree run` sets it up. Before each, it must be converged and within 0.5 m of the
simulated truth. Then the fault is injected through the simulated device's own controls (the
real drivers see a pulled cable, garbage on the line, a stalled stream, a covered lens, a
receiver that freezes or jumps, an IMU whose fusion is stuck), held for the scenario's
duration, and lifted. A scenario is

- **survived** when the process, every sensor thread, the perception worker and the filter
  loop are alive afterwards, snapshots kept being published, and the scenario's own verdict
  found nothing wrong (each checks that the appliance noticed its fault the way it should:
  damaged frames rejected, GNSS dropped as odometry, dead reckoning published, ...);
- **localization kept** when no converged estimate during or after the fault was more than
  `SUCCESS_RADIUS_M` from the truth, and it was converged and within it again within
  `RECOVERY_LIMIT_S` of the fault's end;
- **data lost** when the recorder dropped or failed to write anything meanwhile (or, for a
  scenario that takes the disk away, when anything already written was lost);
- **recovery_s**: from the fault's end until a second of snapshots (15 in a row) are
  converged within the radius again.

The scenarios with `odometry = "gnss"` (frozen fixes, the jump, the drift) run with GNSS
odometry configured, as the display switches it: GNSS faults do not reach a filter that does
not use GNSS. After a GNSS fault GNSS is used again only after 10 s of clean fixes (and the
drift test's 10 s window), so the registry keeps those scenarios apart; a scenario waits at
its baseline until its source is in use.

The standalone scenarios (process faults, malformed input files) run after them, each in its
own process or none, and judge themselves.
"""

from __future__ import annotations

import importlib
import logging
import math
import os
import random
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from seetree_appliance.errors import SeeTreeError
from seetree_appliance.selftest.common import (
    BASELINE_LIMIT_S,
    CONFIGS,
    RECOVERY_LIMIT_S,
    SUCCESS_RADIUS_M,
    FaultContext,
    LiveScenario,
    Scenario,
    ScenarioResult,
    StandaloneScenario,
    Watch,
    alive,
    recorder_losses,
    sim_config_text,
    wait_for,
)

__all__ = ["RECOVERY_LIMIT_S", "SCENARIOS", "SUCCESS_RADIUS_M", "ScenarioResult", "all_scenarios", "run_fault_suite"]

REPO_CONFIG = CONFIGS / "laptop-soak.toml"
# The other scenario modules, each with its own SCENARIOS, in the order the summary lists them.
SCENARIO_MODULES = ("disk_faults", "process_faults", "input_faults", "network_faults")
IMU_PICKUP_LIMIT_S = 20.0  # an IMU that starts answering is in use within this (an open try is 5 s, backoff up to 5 s)
GNSS_DROP_LIMIT_S = 2.0  # frozen fixes: GNSS odometry dropped within this (0.5 m of wheel travel at 0.4 m/s: 1.25 s)
IMU_STUCK_LIMIT_S = 1.5  # a stuck IMU fusion: its heading dropped within this (ImuWatch: 0.5 s and 0.2 m)
DR_MIN_FRACTION = 0.5  # of the dead-reckoned snapshots due while no frame comes (10 Hz after 0.5 s)


def _garbage(n: int, seed: int) -> bytes:
    rng = random.Random(seed)
    return bytes(rng.randrange(256) for _ in range(n))


def _mark(ctx: FaultContext, **values) -> None:
    ctx.state.update(values, t_inject=time.monotonic())


def _note(ctx: FaultContext, text: str) -> None:
    ctx.state["note"] = "; ".join(filter(None, (ctx.state.get("note", ""), text)))


def _heading_now(ctx: FaultContext) -> float:
    truth = ctx.app.sim_truth_at(time.monotonic())
    return float(truth["heading_rad"]) if truth is not None else 0.0


def _first_switch(ctx: FaultContext, away_from: str | None = None, to: str | None = None,
                  since: str = "t_inject") -> float | None:
    """Seconds from the injection (or another mark in ctx.state, `since`) to the first step whose
    increment came from another source than `away_from` (or from `to`), None if none did."""
    t0 = ctx.state[since]
    for t, source, _ in list(ctx.app.owner.increment_sources):
        if t >= t0 and ((away_from is not None and source != away_from) or (to is not None and source == to)):
            return t - t0
    return None


# -- camera ---------------------------------------------------------------------------------------------
def _dr_start(ctx: FaultContext) -> None:
    ctx.state["dr0"] = ctx.app.owner.dead_reckoned


def _dr_verdict(hold_s: float) -> Callable[[FaultContext], str | None]:
    """The fault silenced the camera: dead-reckoned estimates were published meanwhile."""
    from seetree_appliance.runtime.owner import DR_AFTER_S, DR_PERIOD_S

    def verdict(ctx: FaultContext) -> str | None:
        n = ctx.app.owner.dead_reckoned - ctx.state["dr0"]
        due = max(1, int((hold_s - DR_AFTER_S) / DR_PERIOD_S))
        _note(ctx, f"{n} dead-reckoned estimates while no frame came")
        if n < DR_MIN_FRACTION * due:
            return f"only {n} dead-reckoned estimates published while the camera gave nothing (about {due} due)"
        return None

    return verdict


def _camera_rejected(ctx: FaultContext) -> dict[str, int]:
    return dict(ctx.app.threads["camera"].source.stats()["rejected"])


def _corrupt(ctx: FaultContext) -> None:
    cam = ctx.rig.camera
    _mark(ctx, sent0=dict(cam.faults_sent), rejected0=_camera_rejected(ctx),
          perception0=dict(ctx.app.perception.rejected))
    cam.corrupt_next(8, "truncated")
    cam.corrupt_next(8, "garbled")


def _corrupt_verdict(ctx: FaultContext) -> str | None:
    cam = ctx.rig.camera
    kinds = ("truncated", "garbled")
    sent = lambda: {k: cam.faults_sent[k] - ctx.state["sent0"][k] for k in kinds}
    rejected = lambda: {k: _camera_rejected(ctx).get(k, 0) - ctx.state["rejected0"].get(k, 0) for k in kinds}
    wait_for(lambda: sum(sent().values()) >= 16 and rejected() == sent(), 5.0, ctx.stop)
    got, want = rejected(), sent()
    p0, p1 = ctx.state["perception0"], ctx.app.perception.rejected
    failed = {k: p1.get(k, 0) - p0.get(k, 0) for k in ("error", "bad frame") if p1.get(k, 0) > p0.get(k, 0)}
    _note(ctx, f"damaged framesets sent {want}, rejected by the driver {got}")
    if got != want:
        return f"the driver rejected {got} of the damaged framesets sent ({want})"
    if failed:
        return f"perception failed on frames meanwhile ({failed}: {ctx.app.perception.last_error})"
    return None


def _lens(kind: str, hold_s: float) -> LiveScenario:
    def inject(ctx: FaultContext) -> None:
        _dr_start(ctx)
        _mark(ctx, blind0=ctx.app.perception.rejected.get("blind", 0))
        ctx.rig.camera.cover_lens(kind)

    dr = _dr_verdict(hold_s)

    def verdict(ctx: FaultContext) -> str | None:
        blind = ctx.app.perception.rejected.get("blind", 0) - ctx.state["blind0"]
        _note(ctx, f"{blind} frames judged blind")
        if blind == 0:
            return "no frame was judged blind: the covered lens gave the filter empty observations"
        return dr(ctx)

    what = {"dark": "the lens covered (a hand, or the night: no picture, no depth)",
            "blank": "the lens blanked (mud or a cap: a flat grey picture, no depth)"}[kind]
    return LiveScenario(f"camera_lens_{kind}", f"{what} for {hold_s:g} s", hold_s, inject,
                        lambda c: c.rig.camera.uncover_lens(), verdict, category="camera")


# -- GNSS -----------------------------------------------------------------------------------------------
def _gnss_driver(ctx: FaultContext) -> dict:
    return ctx.app.threads["gnss"].stats()["driver"]


def _bad_checksums(ctx: FaultContext) -> None:
    _mark(ctx, bad0=_gnss_driver(ctx)["bad_checksums"], epochs0=ctx.rig.gnss.sent_count)
    for _ in range(12):
        ctx.rig.gnss.corrupt_next_checksum()


def _bad_checksums_verdict(ctx: FaultContext) -> str | None:
    dev = ctx.rig.gnss

    def corrupted() -> int:
        n = dev.sent_count - ctx.state["epochs0"]
        return sum(len(e.corrupted) for e in list(dev.sent)[-n:]) if n > 0 else 0

    counted = lambda: _gnss_driver(ctx)["bad_checksums"] - ctx.state["bad0"]
    wait_for(lambda: corrupted() >= 12 and counted() >= corrupted(), 5.0, ctx.stop)
    _note(ctx, f"{corrupted()} sentences sent with a bad checksum, {counted()} counted and skipped by the driver")
    if counted() != corrupted():
        return f"the driver counted {counted()} bad checksums of {corrupted()} sent"
    return None


def _health_counts(ctx: FaultContext) -> dict[str, int]:
    return dict(ctx.app.owner.supervision.gnss_health.counts)


def _gnss_fault(name: str, what: str, hold_s: float, start: Callable[[FaultContext], None],
                end: Callable[[FaultContext], None], problem: str, limit_s: float | None) -> LiveScenario:
    """A GNSS position fault under GNSS odometry: GnssHealth must call it `problem` and the loop
    must stop using GNSS increments (within `limit_s`; None: if it is noticed at all)."""

    def inject(ctx: FaultContext) -> None:
        _mark(ctx, counts0=_health_counts(ctx))
        start(ctx)

    def verdict(ctx: FaultContext) -> str | None:
        seen = _health_counts(ctx)[problem] - ctx.state["counts0"][problem]
        t0 = ctx.state["t_inject"]
        dropped = next((t - t0 for t, source, _ in list(ctx.app.owner.supervision.selector.switches)
                        if t >= t0 and source != "gnss"), None)
        _note(ctx, f"GnssHealth: {seen} fixes judged {problem}; GNSS odometry dropped "
                   + (f"{dropped:.2f} s after the fault began" if dropped is not None else "never"))
        if limit_s is None:
            return None  # slow enough to pass unnoticed: the localization criteria judge it
        if not seen:
            return f"GnssHealth did not judge any fix {problem}"
        if dropped is None or dropped > limit_s:
            return f"GNSS odometry was not dropped within {limit_s:g} s of the fault"
        return None

    return LiveScenario(name, what, hold_s, inject, end, verdict, category="gnss", odometry="gnss")


def _jump(ctx: FaultContext) -> None:
    h = _heading_now(ctx)  # along the travel: what GNSS increments would turn into distance
    ctx.rig.gnss.jump(20.0 * math.cos(h), 20.0 * math.sin(h))


def _drift(ctx: FaultContext) -> None:
    ctx.rig.gnss.drift(0.25, _heading_now(ctx))


# -- IMU ------------------------------------------------------------------------------------------------
def _imu_silent_at_start(ctx: FaultContext) -> None:
    ctx.app.rig.imu.silent = True  # it reads what the host sends and never answers: the constructor blocks


def _imu_answers(ctx: FaultContext) -> None:
    app = ctx.app
    ready, silent = app.readiness()
    _mark(ctx, samples0=app.threads["imu"].stats()["samples"], ready=ready, silent=silent,
          watchdog=app.watchdog.problem(), source0=app.owner._step_source)
    app.rig.imu.silent = False


def _imu_answers_verdict(ctx: FaultContext) -> str | None:
    app, st = ctx.app, ctx.state
    problems = []
    if st["samples0"]:
        problems.append("the IMU delivered before it was told to answer")
    if not st["ready"]:
        problems.append(f"not ready (READY=1) without the IMU (silent: {', '.join(st['silent'])})")
    if st["watchdog"]:
        problems.append(f"the watchdog would not ping systemd without the IMU: {st['watchdog']}")
    if st["source0"] == "wheel_imu":
        problems.append("the increments claimed wheel_imu without an IMU")
    got = wait_for(lambda: app.threads["imu"].stats()["samples"] > 0, IMU_PICKUP_LIMIT_S, ctx.stop)
    picked = time.monotonic() - st["t_inject"]
    used = wait_for(lambda: app.owner._step_source == "wheel_imu", 5.0, ctx.stop)
    _note(ctx, f"localized without the IMU ({st['source0']} odometry); the IMU delivered "
               + (f"{picked:.1f} s after it answered" if got else "never") + ", wheel_imu "
               + ("in use again" if used else "not in use"))
    if not got:
        problems.append(f"the IMU was not picked up within {IMU_PICKUP_LIMIT_S:g} s of answering")
    elif not used:
        problems.append("the IMU delivers but wheel_imu is not in use")
    return "; ".join(problems) or None


def _imu_unplug(ctx: FaultContext) -> None:
    _mark(ctx)
    ctx.rig.imu.unplug()


def _imu_replug_verdict(ctx: FaultContext) -> str | None:
    """The unplugged IMU was bridged by the wheels, and wheel_imu was in use again soon after the
    cable went back in."""
    owner = ctx.app.owner
    bridged = _first_switch(ctx, away_from="wheel_imu")
    used = wait_for(lambda: owner._step_source == "wheel_imu"
                    and _first_switch(ctx, to="wheel_imu", since="t_end") is not None, IMU_PICKUP_LIMIT_S, ctx.stop)
    back = _first_switch(ctx, to="wheel_imu", since="t_end")
    _note(ctx, ("bridged " + (f"{bridged:.2f} s after the unplug" if bridged is not None else "never"))
          + ", wheel_imu again " + (f"{back:.2f} s after the replug" if back is not None else "never"))
    if bridged is None:
        return "the unplugged IMU was not bridged by another source"
    if not used or back is None:
        return f"wheel_imu not in use again within {IMU_PICKUP_LIMIT_S:g} s of the replug"
    return None


def _imu_stale(ctx: FaultContext) -> None:
    _mark(ctx, frozen0=ctx.app.owner.imu.frozen_count)
    ctx.rig.imu.freeze_rotation()


def _imu_stale_verdict(ctx: FaultContext) -> str | None:
    owner = ctx.app.owner
    seen = owner.imu.frozen_count - ctx.state["frozen0"]
    bridged = _first_switch(ctx, to="wheel")
    back = wait_for(lambda: owner._step_source == "wheel_imu", 5.0, ctx.stop)
    noticed = seen and bridged is not None
    _note(ctx, "stuck IMU " + (f"noticed, wheel heading {bridged:.2f} s after the freeze" if noticed else "not noticed")
          + ("; wheel_imu again after it" if back else ""))
    if not seen or bridged is None or bridged > IMU_STUCK_LIMIT_S:
        return f"the stuck IMU was not replaced by the wheels' heading within {IMU_STUCK_LIMIT_S:g} s"
    if not back:
        return "wheel_imu not in use again after the IMU moved again"
    return None


# The device scenarios, in the order they run: the three under GNSS odometry kept apart (GNSS is
# used again only after 10 to 20 s of clean fixes), the other GNSS faults after the last of them.
SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    LiveScenario("imu_no_answer_at_start", "the IMU does not answer at power-on (the BNO08x constructor would "
                 "block for ever); it answers once the appliance localizes without it", 0.0, _imu_answers,
                 verdict=_imu_answers_verdict, category="imu", before_start=_imu_silent_at_start),
    _gnss_fault("gnss_frozen", "the GNSS receiver repeats the same position for 3 s (GNSS odometry)", 3.0,
                lambda c: c.rig.gnss.freeze(), lambda c: c.rig.gnss.unfreeze(), "frozen", GNSS_DROP_LIMIT_S),
    LiveScenario("camera_unplug", "the camera's cable out for 5 s, then back in", 5.0,
                 lambda c: (_dr_start(c), c.rig.camera.unplug()), lambda c: c.rig.camera.replug(),
                 _dr_verdict(5.0), category="camera"),
    LiveScenario("camera_frames_stop", "the camera attached but sending no frames for 10 s", 10.0,
                 lambda c: (_dr_start(c), c.rig.camera.pause_frames()), lambda c: c.rig.camera.resume_frames(),
                 _dr_verdict(10.0), category="camera"),
    _gnss_fault("gnss_jump", "every GNSS position 20 m ahead for 3 s, then back (GNSS odometry)", 3.0,
                _jump, lambda c: c.rig.gnss.jump(0.0, 0.0), "jump", 0.5),
    LiveScenario("camera_corrupt_frames", "8 truncated and 8 garbled framesets in a row", 0.0, _corrupt,
                 verdict=_corrupt_verdict, category="camera"),
    _lens("dark", 3.0),
    _lens("blank", 3.0),
    LiveScenario("imu_unplug", "the IMU's cable out for 3 s", 3.0,
                 _imu_unplug, lambda c: c.rig.imu.replug(), _imu_replug_verdict, category="imu"),
    LiveScenario("imu_reset", "the BNO085 resets itself mid-run", 0.0, lambda c: c.rig.imu.reset(), category="imu"),
    LiveScenario("imu_stale_rotation", "the IMU keeps reporting but its rotation stops changing for 3 s", 3.0,
                 _imu_stale, lambda c: c.rig.imu.unfreeze_rotation(), _imu_stale_verdict, category="imu"),
    _gnss_fault("gnss_drift", "the GNSS position walks away along the travel at 0.25 m/s for 6 s, then snaps "
                "back (GNSS odometry)", 6.0, _drift, lambda c: c.rig.gnss.drift(0.0), "drift", None),
    LiveScenario("wheel_stall", "no wheel odometry for 5 s (250 samples)", 5.0, lambda c: c.rig.wheel.unplug(250),
                 category="wheel"),
    LiveScenario("wheel_garbage", "malformed and random datagrams on the wheel port", 0.0,
                 lambda c: [c.rig.wheel.inject(b) for b in (b"$SEEWO,1,2*00\r\n", b"not a line\r\n",
                                                             _garbage(300, 2), b"$SEEWO,nan,inf,1*7F\r\n")],
                 category="wheel"),
    LiveScenario("gnss_unplug", "the GNSS receiver's cable out for 5 s", 5.0,
                 lambda c: c.rig.gnss.unplug(), lambda c: c.rig.gnss.replug(), category="gnss"),
    LiveScenario("gnss_garbage", "2 KiB of random bytes on the GNSS line", 0.0,
                 lambda c: c.rig.gnss.inject_garbage(_garbage(2048, 1)), category="gnss"),
    LiveScenario("gnss_bad_checksums", "12 NMEA sentences in a row with a wrong checksum", 0.0, _bad_checksums,
                 verdict=_bad_checksums_verdict, category="gnss"),
)}


def all_scenarios() -> dict[str, Scenario]:
    """Every scenario, the device ones first, then each module's in SCENARIO_MODULES order."""
    out: dict[str, Scenario] = dict(SCENARIOS)
    for name in SCENARIO_MODULES:
        try:
            module = importlib.import_module(f"seetree_appliance.selftest.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"seetree_appliance.selftest.{name}":
                raise
            continue
        for key, sc in module.SCENARIOS.items():
            if key in out:
                raise RuntimeError(f"fault scenario {key!r} is defined twice")
            out[key] = sc
    return out


def _baseline(ctx: FaultContext, sc: LiveScenario) -> float | None:
    """Seconds until the appliance is converged within the radius (and, for a scenario with its own
    odometry, that source is in use), None after BASELINE_LIMIT_S."""
    from seetree_appliance.runtime.owner import Command

    app, watch, stop = ctx.app, ctx.watch, ctx.stop
    t0 = time.monotonic()
    while time.monotonic() - t0 < BASELINE_LIMIT_S and not stop.is_set():
        if watch.wait_good(BASELINE_LIMIT_S - (time.monotonic() - t0), stop) is None:
            return None
        if not sc.odometry or app.owner.odometry_source == sc.odometry:
            return time.monotonic() - t0
        # switched only once localized: what is tested is the fault, not a start on another source
        if app.owner.configured_source != sc.odometry:
            app.owner.commands.put(Command("odometry", sc.odometry))
        latest = app.hub.latest()
        app.hub.wait_newer(latest.seq if latest else -1, timeout_s=0.5)
    return None


def _run_live(ctx: FaultContext, sc: LiveScenario) -> ScenarioResult:
    from seetree_appliance.runtime.owner import Command

    app, watch, stop = ctx.app, ctx.watch, ctx.stop
    t_start = time.monotonic()
    try:
        settle = _baseline(ctx, sc)
        if settle is None:
            why = f"not converged within {SUCCESS_RADIUS_M} m" + (f" on {sc.odometry} odometry" if sc.odometry else "")
            ctx.emit(f"{sc.name}: no baseline ({why})")
            return ScenarioResult(sc.name, alive(app)[0], False, False, math.inf,
                                  f"not localized before the fault (baseline: {why})")
        ctx.state = {}
        drops0, errors0 = recorder_losses(app)
        seq0 = app.hub.latest().seq
        t_fault = time.monotonic()
        ctx.state["t_fault"] = t_fault
        ctx.emit(f"{sc.name}: {sc.what}")
        problems: list[str] = []
        try:
            sc.inject(ctx)
            if sc.hold_s > 0:
                stop.wait(sc.hold_s)  # the fault's duration (what is being tested), not synchronisation
        except Exception as exc:  # the scenario could not inject its fault: a result, not the end of the suite
            problems.append(f"the fault could not be injected: {exc!r}")
        finally:
            try:
                sc.lift(ctx)
            except Exception as exc:
                problems.append(f"the fault could not be lifted: {exc!r}")
        t_end = time.monotonic()
        ctx.state["t_end"] = t_end
        recovery = watch.wait_good(RECOVERY_LIMIT_S, stop)
        rows = watch.since(t_fault)
        ctx.state["rows"] = rows  # the snapshots judged (tools/fault_repeats.py describes their worst)
        errors = [e for _, _, conv, e in rows if conv and e is not None]
        worst = max(errors) if errors else 0.0
        ok, why = alive(app)
        if why:
            problems.append(why)
        if app.hub.latest().seq <= seq0:
            problems.append("no snapshot published after the fault")
        try:
            own = sc.verdict(ctx)
        except Exception as exc:  # the scenario's own check failed: a result, not the end of the suite
            own = f"the scenario's verdict failed: {exc!r}"
        if own:
            problems.append(own)
        drops1, errors1 = recorder_losses(app)
        if "data_lost" in ctx.state:  # the scenario took the disk away: it judges what was lost
            lost = bool(ctx.state["data_lost"])
        else:
            lost = drops1 > drops0 or errors1 > errors0
        left = any(conv and e is not None and e > SUCCESS_RADIUS_M for _, _, conv, e in rows)
        kept = recovery is not None and not left
        if not kept:  # what the miss was made of, for whoever reads the result
            _note(ctx, watch.describe(rows, t_fault) + f" (fault {t_end - t_fault:.1f} s long)")
        res = ScenarioResult(sc.name, not problems, kept, lost, recovery if recovery is not None else math.inf,
                             "; ".join(problems + ([ctx.state["note"]] if ctx.state.get("note") else [])), worst)
        ctx.emit(f"  survived {res.survived}, localization kept {res.localization_kept}, data lost {res.data_lost}, "
                 f"recovery {res.as_dict()['recovery_s']} s, worst converged error {worst:.2f} m"
                 f"{'  (' + res.detail + ')' if res.detail else ''}  [fault {t_end - t_fault:.1f} s, "
                 f"{time.monotonic() - t_start:.1f} s in all]")
        return res
    finally:
        if sc.odometry and app.owner.configured_source != app.cfg.localization.odometry:
            app.owner.commands.put(Command("odometry", app.cfg.localization.odometry))


def _run_standalone(ctx: FaultContext, sc: StandaloneScenario) -> ScenarioResult:
    ctx.emit(f"{sc.name}: {sc.what}")
    ctx.state = {}
    try:
        res = sc.run(ctx)
    except Exception as exc:  # a scenario's own failure is a result, not the end of the suite
        res = ScenarioResult(sc.name, False, False, False, math.inf, f"the scenario failed: {exc!r}")
    ctx.emit(f"  survived {res.survived}, localization kept {res.localization_kept}, data lost {res.data_lost}, "
             f"recovery {res.as_dict()['recovery_s']} s{'  (' + res.detail + ')' if res.detail else ''}")
    return res


def _run_live_appliance(ctx: FaultContext, live: list[LiveScenario], base: Path,
                        results: dict[str, ScenarioResult]) -> None:
    """One appliance, logging as `seetree run` does, for every live scenario in turn."""
    from seetree_appliance.runtime.app import Appliance
    from seetree_appliance.runtime.logs import StatsLine, setup_logging

    cfg = ctx.tmp / "seetree.toml"
    # Segments of 15 s: a disk fault finds closed segments and a short open one to check.
    cfg.write_text(sim_config_text(base, ctx.tmp, replace={"[recording]\n": "[recording]\nsegment_s = 15.0\n"}))
    app = Appliance.from_config_file(str(cfg))
    if app.rig is None:
        raise SeeTreeError(f"{base}: the fault suite needs simulated devices (source = \"sim\")")
    root_level = logging.getLogger().level
    ctx.logs = setup_logging(app.cfg.logging)
    stats = StatsLine(app.stats_line, interval_s=app.cfg.logging.stats_interval_s)
    ctx.app, ctx.watch = app, Watch(app)
    try:
        for sc in live:
            if sc.before_start is not None:
                sc.before_start(ctx)
        app.start()
        stats.start()
        for sc in live:
            results[sc.name] = _run_live(ctx, sc)
    finally:
        ctx.stop.set()
        ctx.watch.unsubscribe()
        stats.stop()
        app.stop()
        ctx.logs.close()
        logging.getLogger().setLevel(root_level)
        ctx.app, ctx.watch, ctx.logs = None, None, None
        ctx.stop.clear()


def held_at_least(scenarios: list[LiveScenario], min_hold_s: float | None) -> list[LiveScenario]:
    """The scenarios with every timed fault shorter than `min_hold_s` held that long (one-off
    events, hold 0, stay as they are)."""
    if min_hold_s is None:
        return list(scenarios)
    return [replace(sc, hold_s=min_hold_s, what=f"{sc.what} (held {min_hold_s:g} s)")
            if 0 < sc.hold_s < min_hold_s else sc for sc in scenarios]


def run_fault_suite(names: list[str] | None = None, *, config_path: str | Path | None = None,
                    emit: Callable[[str], None] = print, min_hold_s: float | None = None) -> list[ScenarioResult]:
    """Runs the named scenarios (default: all) and returns their results in the order asked:
    the live ones in one appliance (those with `before_start` first), then the standalone ones.
    `min_hold_s` lengthens every timed fault shorter than it (longer outages, same checks)."""
    registry = all_scenarios()
    names = list(registry) if not names else list(names)
    unknown = [n for n in names if n not in registry]
    if unknown:
        raise SeeTreeError(f"unknown fault scenario(s) {', '.join(unknown)}; choose from {', '.join(registry)}")
    base = Path(config_path) if config_path else REPO_CONFIG
    tmp = Path(tempfile.mkdtemp(prefix="seetree-faults-"))
    ctx = FaultContext(tmp=tmp, emit=emit)
    results: dict[str, ScenarioResult] = {}
    live = [registry[n] for n in names if isinstance(registry[n], LiveScenario)]
    live = held_at_least(live, min_hold_s)
    live.sort(key=lambda sc: sc.before_start is None)  # stable: otherwise in the order asked
    standalone = [registry[n] for n in names if isinstance(registry[n], StandaloneScenario)]
    try:
        if live:
            _run_live_appliance(ctx, live, base, results)
        for sc in standalone:
            results[sc.name] = _run_standalone(ctx, sc)
    finally:
        if os.environ.get("SEETREE_KEEP_FAULT_DIR") is None:  # set it to look at the recording and logs
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            emit(f"kept {tmp}")
    return [results[n] for n in names]
