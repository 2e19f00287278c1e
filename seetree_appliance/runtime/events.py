"""What the filter owner loop consumes besides raw sensor samples, as recordable values.

- `TrunkObservations`: the perception worker's output for one camera frame (vehicle frame).
- `FilterEvent`: a (re)initialisation of the filter, or a reset, with the seed of the new
  filter's random generator: the decisions that depend on things outside the sensor streams
  (a checkpoint file, the display's commands, the lost detector's randomised checks).

The owner records both (runtime/recorder.py, format in recording_reader.py), so that
`seetree replay` (runtime/replay.py) can run the same filter steps again and reproduce the
recorded estimates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from seetree_appliance.localization.params import StartArea

# When an event applies, relative to the frame it names.
PHASES = ("before_frame", "after_frame", "command")


@dataclass(frozen=True)
class TrunkObservations:
    receipt_s: float  # the frame's receipt stamp (the time the observations are of)
    frame_number: int
    xy_m: np.ndarray  # (n, 2) vehicle frame, read-only
    width_m: np.ndarray  # (n,)
    is_post: np.ndarray  # (n,) bool
    vo_forward_m: float  # NaN without VO or where it failed
    perception_ms: float


@dataclass(frozen=True)
class FilterEvent:
    """One change of the filter that is not a predict/update step.

    kind "initialize": a new filter of `n_particles` (0: the density rule) in the area, drawn with
    `seed`; kind "reset": the filter is dropped (the next frame starts it by the start policy);
    kind "odometry": the configured odometry source is now `source`.
    phase "before_frame": applied at frame `frame_number` before its update (the start policy);
    "after_frame": after that frame's update (the lost detector); "command": between frames,
    after frame `frame_number` (-1: before any frame), on a command from the display.
    """

    receipt_s: float  # the frame's receipt stamp (commands: the owner's clock)
    frame_number: int
    kind: str  # "initialize", "reset", "odometry" (the new configured source in `source`), "pause",
    # "resume", "params" (every parameter override now in force, as JSON in `reason`)
    phase: str  # one of PHASES
    reason: str = ""
    source: str = ""  # the start policy's source tag ("checkpoint", "gnss", "configured", "global", ...)
    seed: int = 0
    n_particles: int = 0
    is_global: bool = True
    centre_x_m: float = math.nan
    centre_y_m: float = math.nan
    width_m: float = math.nan
    height_m: float = math.nan
    rotation_rad: float = 0.0
    heading_centre_rad: float = 0.0
    heading_range_rad: float = 0.0
    both_directions: bool = True

    @classmethod
    def initialize(cls, receipt_s: float, frame_number: int, phase: str, area: StartArea, *, seed: int,
                   n_particles: int | None, reason: str, source: str | None, is_global: bool) -> FilterEvent:
        return cls(receipt_s, frame_number, "initialize", phase, reason, source or "", int(seed),
                   int(n_particles or 0), bool(is_global), area.centre_x_m, area.centre_y_m, area.width_m,
                   area.height_m, area.rotation_rad, area.heading_centre_rad, area.heading_range_rad,
                   area.both_directions)

    @property
    def area(self) -> StartArea:
        return StartArea(self.centre_x_m, self.centre_y_m, self.width_m, self.height_m, self.rotation_rad,
                         self.heading_centre_rad, self.heading_range_rad, self.both_directions)
