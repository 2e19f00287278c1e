"""Time visual odometry (SIFT and ORB) on synthetic 848x480 RGB-D frames.

    .venv/bin/python tools/bench_visual_odometry.py [--frames 30] [--step-m 0.04]

The frames are the tests' scene (tests/test_odometry_visual.py): a textured backdrop at 1.5 m
with three trunks in front, the camera driving forward by --step-m per frame. Rendering is
done before timing; the figure is `VisualStep.elapsed_ms` (time.perf_counter inside `step`:
resize, median filter, detection, matching, PnP). It also prints the along-track error
against the known motion, so a fast but wrong setting shows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_odometry_visual import forward_centre, render

from seetree_appliance.odometry.visual import VisualOdometry, along_track_series
from seetree_appliance.odometry.visual_params import VisualOdometryParams
from seetree_appliance.perception.width.geometry import D435_COLOUR_848x480


def run(frames: list, step_m: float, **settings) -> str:
    vo = VisualOdometry(D435_COLOUR_848x480, VisualOdometryParams(**settings))
    vo.step(*frames[0])  # warm-up: the first call pays for allocations; also the first frame
    steps = [vo.step(*f) for f in frames[1:]]
    ms = np.array([s.elapsed_ms for s in steps])
    error_mm = (along_track_series(steps) - step_m) * 1e3
    failed = sum(not s.ok for s in steps)
    label = " ".join(f"{k}={v}" for k, v in settings.items())
    return (f"{label:<48} median {np.median(ms):7.1f} ms/frame  p90 "
            f"{np.percentile(ms, 90):7.1f} ms  inliers {np.median([s.inliers for s in steps]):6.0f}  "
            f"|error| median {np.nanmedian(np.abs(error_mm)):.2f} mm  failed {failed}/{len(steps)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--step-m", type=float, default=0.04)
    args = parser.parse_args()
    frames = [render(forward_centre(k * args.step_m), D435_COLOUR_848x480) for k in range(args.frames + 1)]
    print(f"{args.frames} frame pairs, 848x480, {args.step_m * 100:.0f} cm per frame")
    for image_scale in (0.5, 1.0):
        for settings in ({"detector": "sift"}, {"detector": "sift", "sift_matcher": "flann"}, {"detector": "orb"}):
            print(run(frames, args.step_m, image_scale=image_scale, **settings), flush=True)


if __name__ == "__main__":
    main()
