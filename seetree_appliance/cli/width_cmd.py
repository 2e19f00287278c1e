"""`seetree width-analysis`: the width pipeline over a dataset with ground-truth widths."""

from __future__ import annotations

import json
import os

DEFAULT_MODEL = "models/trunks.onnx"


def register(subparsers) -> None:
    p = subparsers.add_parser("width-analysis", help="run the trunk-width pipeline over a dataset with ground truth")
    p.add_argument("--dataset", required=True, help="folder with rgb/, depth/ and data/ (reference layout)")
    p.add_argument("--model", default=DEFAULT_MODEL, help="ONNX segmentation model (default: %(default)s)")
    p.add_argument("--providers", default="tensorrt,cuda,cpu", help="provider preference (default: %(default)s)")
    p.add_argument("--json", required=True, help="write the summary here")
    p.add_argument("--csv", help="per-image CSV (default: beside --json, <name>_images.csv)")
    p.add_argument("--every-nth", type=int, default=1, help="use every n-th image (default: all)")
    p.set_defaults(func=_width_analysis)


def _width_analysis(args) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from seetree_appliance.errors import DataError
    from seetree_appliance.perception import Segmenter, SegmenterConfig, analysis
    from seetree_appliance.perception.width import WidthPipeline, WidthPipelineParams

    if args.every_nth < 1:
        raise DataError("--every-nth must be >= 1")
    dataset = Path(args.dataset)
    if not dataset.is_dir():
        raise DataError(f"--dataset {dataset}: no such folder.")
    images = analysis.dataset_images(dataset)
    providers = tuple(s.strip() for s in args.providers.split(",") if s.strip())
    segmenter = Segmenter(args.model, SegmenterConfig(providers=providers))
    pipeline = WidthPipeline(WidthPipelineParams(), segmenter=segmenter)
    total = len(range(0, len(images), args.every_nth))
    with tqdm(total=total, desc="width analysis", unit="image") as bar:
        results = analysis.analyse(dataset, lambda rgb, depth, src: pipeline.run(rgb, depth, source=src),
                                   every_nth=args.every_nth, progress=bar.update,
                                   edge=pipeline.params.edge_filter)
    summary = analysis.summarize(results)
    summary.update(dataset=str(dataset), model=args.model, provider=segmenter.active_provider)
    json_path = Path(args.json)
    csv_path = Path(args.csv) if args.csv else json_path.with_name(json_path.stem + "_images.csv")
    try:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        analysis.write_csv(results, csv_path)
        tmp = json_path.with_name(json_path.name + ".tmp")
        tmp.write_text(json.dumps(analysis.finite_or_none(summary), indent=2))
        os.replace(tmp, json_path)
    except OSError as exc:
        raise DataError(f"could not write the results ({exc.filename}: {exc.strerror}).") from None
    print(f"{summary['images']} images, {summary['ground_truth_trunks']} ground-truth trunks: "
          f"recall {summary['recall']:.3f}, mean width error {summary['mean_width_error_mm']:.2f} mm, "
          f"mean x error {summary['mean_x_error_px']:.1f} px, {summary['ms_per_image_median']:.1f} ms/image median "
          f"on {segmenter.active_provider}")
    if "recall_all_near" in summary:
        print(f"counted trunks: {summary['counted_trunks_rule']}")
        print(f"trees inside the frame: {summary['ground_truth_trunks_inside_frame']}, recall "
              f"{summary['recall_inside_frame']:.3f}; all trees closer than 2 m: "
              f"{summary['ground_truth_trunks_all_near']}, recall {summary['recall_all_near']:.3f}")
        print(f"posts: {summary['ground_truth_posts']} counted, recall {summary['recall_posts']:.3f}, "
              f"mean width error {summary['mean_width_error_mm_posts']:.2f} mm, "
              f"mean x error {summary['mean_x_error_px_posts']:.1f} px")
    print(f"wrote {json_path} and {csv_path}")
    return 0
