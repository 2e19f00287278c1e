"""Record a simulated two-receiver drive (sim/two_receiver_drive.py) with the appliance's Recorder.

    summary = write_two_receiver_drive(orchard_map, "runs/two_rx", TwoReceiverDrive(runs=12, seed=1))

The drive is written as fast as the recorder takes it (no camera frames), with the recorder's
clock following the simulated receipt clock, so log times and segment names are the drive's.
Every segment's metadata carry `gnss_antennas` (the lever arms, JSON) and `map_path`. The
truth goes beside the segments in `gnss_drift_truth.json`; the recording reader ignores
files that are not segments, and `seetree gnss-drift` compares its result with the truth
when it finds it there.
"""

from __future__ import annotations

import json
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from seetree_appliance.errors import DataError
from seetree_appliance.orchard.model import OrchardMap
from seetree_appliance.sensors.samples import GnssFix, Orientation
from seetree_appliance.sim.config import SimConfig
from seetree_appliance.sim.two_receiver_drive import (
    START_UNIX_NS,
    TwoReceiverDrive,
    simulate_samples,
)

TRUTH_FILE = "gnss_drift_truth.json"
ANTENNAS_METADATA = "gnss_antennas"  # segment metadata key: {"receiver": [x_m, y_m], ...}
FLUSH_EVERY = 4000  # samples between waits for the writer, so its queue never overflows


@dataclass
class DriveSummary:
    directory: Path
    truth_path: Path
    runs: list[dict]
    messages: dict[str, int]
    duration_s: float
    segments: list[str] = field(default_factory=list)


def write_two_receiver_drive(orchard_map: OrchardMap, directory: str | Path, drive: TwoReceiverDrive,
                             sim_config: SimConfig | None = None,
                             progress: Callable[[int], None] | None = None) -> DriveSummary:
    """Simulate the drive and record it into `directory` (new, or holding no recording yet)."""
    from seetree_appliance.fileio import write_json_file
    from seetree_appliance.runtime.recorder import Recorder, RecordingSettings
    from seetree_appliance.runtime.recording_reader import list_segments

    out = Path(directory)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a directory; the drive is written as a recording directory")
    if out.is_dir() and (any(out.glob("*.mcap*")) or (out / TRUTH_FILE).exists()):
        raise DataError(f"{out}: already holds a recording; choose a new directory (nothing was changed)")
    samples, truth = simulate_samples(orchard_map, drive, sim_config)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{out}: cannot create the directory ({exc.strerror or exc})") from None

    clock = [int(samples[0].receipt_s * 1e9)]
    lock = threading.Lock()

    def clock_ns() -> int:  # the recorder's clock follows the drive (its writer thread reads it too)
        with lock:
            return clock[0]

    settings = RecordingSettings(directory=str(out), segment_s=600.0, flush_s=5.0, sync_s=60.0, min_free_mb=16.0,
                                 max_total_mb=1.0e6)
    rec = Recorder(out, settings, clock_ns=clock_ns, wall_ns=lambda: START_UNIX_NS,
                   metadata={ANTENNAS_METADATA: json.dumps(truth["antennas_xy_m"], sort_keys=True),
                             "map_path": drive.map_path, "source": "seetree gnss-drift --simulate"}).start()
    try:
        rec.wait_ready(timeout_s=10.0)  # the first segment opens at the drive's start time
        for i, sample in enumerate(samples, 1):
            with lock:
                clock[0] = max(clock[0], int(sample.receipt_s * 1e9))
            rec.record(sample)
            if i % FLUSH_EVERY == 0:
                if not rec.flush(timeout_s=60.0):
                    break
                if progress:
                    progress(FLUSH_EVERY)
    finally:
        rec.close(timeout_s=60.0)
    st = rec.stats()
    want = Counter("gnss" if isinstance(s, GnssFix) else "imu" for s in samples
                   if isinstance(s, (GnssFix, Orientation)))
    if st["drops"] or st["errors"] or any(st["messages"][k] != n for k, n in want.items()):
        raise DataError(f"{out}: the recorder did not write the whole drive ({st['message']}; wrote "
                        f"{st['messages']['gnss']} of {want['gnss']} fixes and {st['messages']['imu']} of "
                        f"{want['imu']} headings); the segments there are incomplete")
    if progress:
        progress(len(samples) % FLUSH_EVERY)
    truth_path = out / TRUTH_FILE
    write_json_file(truth_path, truth, what="the simulation truth")
    return DriveSummary(out, truth_path, truth["runs"], {k: st["messages"][k] for k in want},
                        float(samples[-1].receipt_s - samples[0].receipt_s),
                        [s.path.name for s in list_segments(out)])
