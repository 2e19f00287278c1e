"""Fault injection against the running appliance on its simulated devices (issue #8).

    results = run_fault_suite(["camera_unplug", "gnss_garbage"])     # or None: every scenario
    [r.as_dict() for r in results]   # {"scenario", "survived", "localization_kept", "data_lost", "recovery_s", ...}

The live scenarios (`LiveScenario`, selftest/common.py) share one appliance: the laptop config
on the long serpentine drive, free ports, a temporary recording directory. Before each, it must
be converged and within 0.5 m of the simulated truth. Then the fault is injected through the
simulated device's own controls (the real drivers see a pulled cable, garbage on the line, a
reset), held for the scenario's duration, and lifted. A scenario is

- **survived** when the process, every sensor thread, the perception worker and the filter
  loop are alive afterwards, snapshots kept being published, and the scenario's own verdict
  found nothing wrong;
- **localization kept** when no converged estimate during or after the fault was more than
  `SUCCESS_RADIUS_M` from the truth, and it was converged and within it again within
  `RECOVERY_LIMIT_S` of the fault's end;
- **data lost** when the recorder dropped or failed to write anything meanwhile (or, for a
  scenario that takes the disk away, when anything already written was lost);
- **recovery_s**: from the fault's end until a second of snapshots (15 in a row) are
  converged within the radius again.

The standalone scenarios (process faults, malformed input files) run after them, each in its
own process or none, and judge themselves.
"""

from __future__ import annotations

import importlib
import math
import os
import random
import shutil
import tempfile
import time
from collections.abc import Callable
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
)

__all__ = ["RECOVERY_LIMIT_S", "SCENARIOS", "SUCCESS_RADIUS_M", "ScenarioResult", "all_scenarios", "run_fault_suite"]

REPO_CONFIG = CONFIGS / "laptop-soak.toml"
# The other scenario modules, each with its own SCENARIOS, in the order the summary lists them.
SCENARIO_MODULES = ("disk_faults", "process_faults", "input_faults", "network_faults")


def _garbage(n: int, seed: int) -> bytes:
    rng = random.Random(seed)
    return bytes(rng.randrange(256) for _ in range(n))


def _gnss_bad(ctx: FaultContext) -> None:
    ctx.rig.gnss.inject_garbage(_garbage(2048, 1))
    for _ in range(5):
        ctx.rig.gnss.corrupt_next_checksum()


# The device scenarios: cables, lines and resets, through the simulated devices' own controls.
SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    LiveScenario("camera_unplug", "the camera's cable out for 10 s, then back in", 10.0,
                 lambda c: c.rig.camera.unplug(), lambda c: c.rig.camera.replug(), category="camera"),
    LiveScenario("gnss_unplug", "the GNSS receiver's cable out for 10 s", 10.0,
                 lambda c: c.rig.gnss.unplug(), lambda c: c.rig.gnss.replug(), category="gnss"),
    LiveScenario("gnss_garbage", "2 KiB of random bytes on the GNSS line and five bad checksums", 0.0, _gnss_bad,
                 category="gnss"),
    LiveScenario("imu_unplug", "the IMU's cable out for 5 s", 5.0,
                 lambda c: c.rig.imu.unplug(), lambda c: c.rig.imu.replug(), category="imu"),
    LiveScenario("imu_reset", "the BNO085 resets itself mid-run", 0.0, lambda c: c.rig.imu.reset(), category="imu"),
    LiveScenario("wheel_stall", "no wheel odometry for 5 s (250 samples)", 5.0, lambda c: c.rig.wheel.unplug(250),
                 category="wheel"),
    LiveScenario("wheel_garbage", "malformed and random datagrams on the wheel port", 0.0,
                 lambda c: [c.rig.wheel.inject(b) for b in (b"$SEEWO,1,2*00\r\n", b"not a line\r\n",
                                                             _garbage(300, 2), b"$SEEWO,nan,inf,1*7F\r\n")],
                 category="wheel"),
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


def _run_live(ctx: FaultContext, sc: LiveScenario) -> ScenarioResult:
    app, watch, stop = ctx.app, ctx.watch, ctx.stop
    settle = watch.wait_good(BASELINE_LIMIT_S, stop)
    if settle is None:
        ctx.emit(f"{sc.name}: no baseline (not converged within {SUCCESS_RADIUS_M} m)")
        return ScenarioResult(sc.name, alive(app)[0], False, False, math.inf,
                              "not localized before the fault (baseline)")
    ctx.state = {}
    drops0, errors0 = recorder_losses(app)
    seq0 = app.hub.latest().seq
    t_fault = time.monotonic()
    ctx.emit(f"{sc.name}: {sc.what}")
    problems: list[str] = []
    try:
        sc.inject(ctx)
        if sc.hold_s > 0:
            stop.wait(sc.hold_s)  # the fault's duration (what is being tested), not synchronisation
    finally:
        sc.lift(ctx)
    t_end = time.monotonic()
    recovery = watch.wait_good(RECOVERY_LIMIT_S, stop)
    rows = watch.since(t_fault)
    errors = [e for _, _, conv, e in rows if conv and e is not None]
    worst = max(errors) if errors else 0.0
    ok, why = alive(app)
    if why:
        problems.append(why)
    if app.hub.latest().seq <= seq0:
        problems.append("no snapshot published after the fault")
    own = sc.verdict(ctx)
    if own:
        problems.append(own)
    drops1, errors1 = recorder_losses(app)
    if "data_lost" in ctx.state:  # the scenario took the disk away: it judges what was lost
        lost = bool(ctx.state["data_lost"])
    else:
        lost = drops1 > drops0 or errors1 > errors0
    left = any(conv and e is not None and e > SUCCESS_RADIUS_M for _, _, conv, e in rows)
    kept = recovery is not None and not left
    res = ScenarioResult(sc.name, not problems, kept, lost, recovery if recovery is not None else math.inf,
                         "; ".join(problems + ([ctx.state["note"]] if ctx.state.get("note") else [])), worst)
    ctx.emit(f"  survived {res.survived}, localization kept {res.localization_kept}, data lost {res.data_lost}, "
             f"recovery {res.as_dict()['recovery_s']} s, worst converged error {worst:.2f} m"
             f"{'  (' + res.detail + ')' if res.detail else ''}  [fault {t_end - t_fault:.1f} s]")
    return res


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


def run_fault_suite(names: list[str] | None = None, *, config_path: str | Path | None = None,
                    emit: Callable[[str], None] = print) -> list[ScenarioResult]:
    """Runs the named scenarios (default: all) and returns their results in registry order:
    the live ones in one appliance, then the standalone ones."""
    from seetree_appliance.runtime.app import Appliance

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
    standalone = [registry[n] for n in names if isinstance(registry[n], StandaloneScenario)]
    try:
        if live:
            cfg = tmp / "seetree.toml"
            cfg.write_text(sim_config_text(base, tmp))
            app = Appliance.from_config_file(str(cfg))
            if app.rig is None:
                raise SeeTreeError(f"{base}: the fault suite needs simulated devices (source = \"sim\")")
            ctx.app, ctx.watch = app, Watch(app)
            app.start()
            try:
                for sc in live:
                    results[sc.name] = _run_live(ctx, sc)
            finally:
                ctx.stop.set()
                ctx.watch.unsubscribe()
                app.stop()
                ctx.app, ctx.watch = None, None
                ctx.stop.clear()
        for sc in standalone:
            results[sc.name] = _run_standalone(ctx, sc)
    finally:
        if os.environ.get("SEETREE_KEEP_FAULT_DIR") is None:  # set it to look at the recording and logs
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            emit(f"kept {tmp}")
    return [results[n] for n in names]
