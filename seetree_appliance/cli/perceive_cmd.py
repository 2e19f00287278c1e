"""`seetree perceive`: one RGB-D frame through the segmenter and the trunk-width pipeline."""

from __future__ import annotations

import json
import os

DEFAULT_MODEL = "models/trunks.onnx"


def register(subparsers) -> None:
    p = subparsers.add_parser("perceive", help="detect trunks and measure their widths in one RGB-D frame")
    p.add_argument("--rgb", required=True, help="colour image (PNG/JPEG)")
    p.add_argument("--depth", required=True, help="16-bit depth PNG aligned to colour (mm)")
    p.add_argument("--model", default=DEFAULT_MODEL, help="ONNX segmentation model (default: %(default)s)")
    p.add_argument("--providers", default="tensorrt,cuda,cpu",
                   help="onnxruntime provider preference, comma-separated (default: %(default)s)")
    p.add_argument("--out", help="write a picture of the result (PNG) here")
    p.add_argument("--json", help="write the detections as JSON here")
    p.set_defaults(func=_perceive)


def _perceive(args) -> int:
    import cv2

    from seetree_appliance.errors import DataError
    from seetree_appliance.perception import Segmenter, SegmenterConfig
    from seetree_appliance.perception.images import read_depth, read_rgb
    from seetree_appliance.perception.width import WidthPipeline, WidthPipelineParams
    from seetree_appliance.perception.width.visualize import visualize_step

    rgb = read_rgb(args.rgb)
    depth = read_depth(args.depth, expect_hw=rgb.shape[:2])
    providers = tuple(s.strip() for s in args.providers.split(",") if s.strip())
    segmenter = Segmenter(args.model, SegmenterConfig(providers=providers))
    result = WidthPipeline(WidthPipelineParams(), segmenter=segmenter).run(rgb, depth, source=args.rgb)
    print(f"{args.rgb}: {len(result.trunks)} trunk(s) kept, {result.total_seconds * 1e3:.1f} ms "
          f"on {segmenter.active_provider}")
    print(f"{'class':6s} {'x_px':>7s} {'cam_x_m':>8s} {'cam_z_m':>8s} {'depth_m':>8s} {'width_mm':>9s} {'conf':>5s}")
    for t in result.trunks:
        print(f"{t.class_name:6s} {t.x_px:7.1f} {t.position_m[0]:8.3f} {t.position_m[1]:8.3f} "
              f"{t.depth_m:8.3f} {t.width_m * 1e3:9.1f} {t.confidence:5.2f}")
    for step in result.steps:
        if step.stats.called and step.stats.instances_out < step.stats.instances_in:
            print(f"  {step.name}: {step.stats.instances_in} -> {step.stats.instances_out}")
    if args.json:
        _write_json(args.json, {"rgb": args.rgb, "depth": args.depth, "model": args.model,
                                "provider": segmenter.active_provider, "ms": result.total_seconds * 1e3,
                                "trunks": [{"class": t.class_name, "x_px": t.x_px, "camera_x_m": t.position_m[0],
                                            "camera_z_m": t.position_m[1], "depth_m": t.depth_m,
                                            "width_m": t.width_m, "confidence": t.confidence}
                                           for t in result.trunks]})
    if args.out:
        picture = visualize_step(result, "width", rgb, depth)
        tmp = args.out + ".tmp.png"
        if not cv2.imwrite(tmp, cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
            raise DataError(f"--out {args.out}: could not write the picture there (directory missing or read-only).")
        os.replace(tmp, args.out)
        print(f"wrote {args.out}")
    return 0


def _write_json(path: str, payload: dict) -> None:
    from seetree_appliance.errors import DataError

    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as fh:
            json.dump(payload, fh, indent=2)
        os.replace(tmp, path)
    except OSError as exc:
        raise DataError(f"--json {path}: could not write it ({exc.strerror}).") from None
    print(f"wrote {path}")
