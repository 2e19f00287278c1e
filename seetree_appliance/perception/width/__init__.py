"""The trunk-width pipeline: detections + aligned depth -> trunk positions and widths.

Ten operations in the original system's order (docs/perception.md, "Trunk-width pipeline"):
segmentation, class filter, largest segment, overlap filter, depth percentile, depth filter,
edge filter, position filter, width, width correction. Each is a function in an `ops_*`
module with its own frozen parameters (`params.py`); `pipeline.py` runs them with timing and
statistics, and `visualize.py` draws what each did. Geometry uses real intrinsics
(`geometry.py`), not the original's field-of-view approximation.
"""

from seetree_appliance.perception.width.geometry import (D435_COLOUR_640x480, D435_COLOUR_848x480,
                                                         D435_COLOUR_PRESETS, Intrinsics)
from seetree_appliance.perception.width.params import (ClassFilterParams, DepthFilterParams, DepthParams,
                                                       EdgeFilterParams, LargestSegmentParams, OverlapFilterParams,
                                                       PositionFilterParams, SegmentationParams, WidthCorrectionParams,
                                                       WidthParams, WidthPipelineParams)
from seetree_appliance.perception.width.pipeline import (OPERATION_NAMES, FrameResult, TrunkMeasurement, WidthPipeline,
                                                         check_frame, run_frame)

__all__ = [
    "D435_COLOUR_640x480", "D435_COLOUR_848x480", "D435_COLOUR_PRESETS", "Intrinsics",
    "ClassFilterParams", "DepthFilterParams", "DepthParams", "EdgeFilterParams", "LargestSegmentParams",
    "OverlapFilterParams", "PositionFilterParams", "SegmentationParams", "WidthCorrectionParams", "WidthParams",
    "WidthPipelineParams", "OPERATION_NAMES", "FrameResult", "TrunkMeasurement", "WidthPipeline", "check_frame",
    "run_frame",
]
