"""`seetree map info|validate|convert|generate|build|update|compare`: look at, check, convert,
make, build from a drive, update from a later drive, and score orchard maps.

Parsers only name options; handlers import the orchard modules when they run, so
`seetree --help` stays fast. Recipe defaults live in orchard/generate.py alone: options
left out here are simply not passed on.
"""

from __future__ import annotations

import argparse
import json

# (recipe field, argparse type, help). Kept in step with OrchardRecipe by a test.
RECIPE_OPTIONS: tuple[tuple[str, type, str], ...] = (
    ("rows", int, "number of rows"),
    ("trees_per_row", int, "tree positions per row"),
    ("row_spacing_m", float, "distance between rows (m)"),
    ("tree_spacing_m", float, "distance between trees along a row (m)"),
    ("row_heading_deg", float, "row direction, degrees CCW from grid east"),
    ("missing_fraction", float, "fraction of tree positions left empty"),
    ("replant_fraction", float, "fraction of tree positions holding a small replant"),
    ("replant_width_min_m", float, "smallest replant trunk (m)"),
    ("replant_width_max_m", float, "largest replant trunk (m)"),
    ("post_every", int, "a trellis post after every K tree positions (0 = none)"),
    ("post_width_min_m", float, "narrowest post (m)"),
    ("post_width_max_m", float, "widest post (m)"),
    ("tree_position_jitter_m", float, "planting error SD along and across the row (m)"),
    ("origin_lat_deg", float, "latitude of the first tree of the first row (deg)"),
    ("origin_lon_deg", float, "longitude of the first tree of the first row (deg)"),
    ("first_row_number", int, "number of the first row"),
    ("test_row_indices", str, "0-based rows holding test trees, comma-separated, e.g. 4,7"),
    ("seed", int, "random seed (same seed, same map)"),
    ("diameter_kernel_sd_m", float, "smoothing SD of the bootstrapped trunk diameters (m)"),
    ("width_bias_m", float, "mean error of the mapped widths (m)"),
    ("width_noise_sd_m", float, "SD of the mapped width error (m)"),
    ("width_growth_m", float, "trunk growth since mapping, added to ground truth only (m)"),
)


def _add_origin(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--origin-lat", type=float, metavar="DEG",
                        help="latitude of x=0,y=0 for a CSV with local x,y columns")
    parser.add_argument("--origin-lon", type=float, metavar="DEG",
                        help="longitude of x=0,y=0 for a CSV with local x,y columns")


def register(subparsers) -> None:
    parser = subparsers.add_parser("map", help="inspect, validate, convert or generate orchard maps",
                                   description="Orchard maps: GeoJSON (see docs/map-format.md).")
    sub = parser.add_subparsers(dest="map_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    info = sub.add_parser("info", help="counts, bounds, spacing, widths and frame of a map")
    info.add_argument("map", help="map file (.geojson, original .json or .csv)")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_origin(info)
    info.set_defaults(func=_info)

    validate = sub.add_parser("validate", help="check a map; prints OK or the first problem (exit 2)")
    validate.add_argument("map", help="map file (.geojson, original .json or .csv)")
    _add_origin(validate)
    validate.set_defaults(func=_validate)

    convert = sub.add_parser(
        "convert", help="convert between GeoJSON, the original SeeTree JSON and CSV",
        description="The output format follows the --out extension: .geojson GeoJSON, "
                    ".json original SeeTree map JSON, .csv CSV (lat/lon).")
    convert.add_argument("--in", dest="src", required=True, metavar="FILE", help="input map")
    convert.add_argument("--out", required=True, metavar="FILE", help="output map")
    _add_origin(convert)
    convert.add_argument("--frame-from", metavar="MAP",
                         help="give the output the metric frame of this map (e.g. after a QGIS export)")
    convert.set_defaults(func=_convert)

    generate = sub.add_parser(
        "generate", help="write a synthetic orchard map from a recipe",
        description="Options left out keep the recipe default (the paper's block); "
                    "--print-recipe shows them.")
    generate.add_argument("--out", metavar="FILE", help="output map (.geojson, .json or .csv)")
    generate.add_argument("--name", help="map name (default: the output file name)")
    generate.add_argument("--print-recipe", action="store_true",
                          help="print the recipe (defaults plus options given) as JSON")
    for field_name, kind, help_text in RECIPE_OPTIONS:
        generate.add_argument("--" + field_name.replace("_", "-"), dest=field_name, type=kind,
                              default=None, help=help_text)
    generate.set_defaults(func=_generate)

    build = sub.add_parser(
        "build", help="build a map from a recorded drive (RGB-D frames, RTK GNSS, IMU heading)",
        description="Detect the trunks in every frame, place them from the RTK antenna through the lever arms "
                    "([gnss] antenna_*, [camera] lever_arm_*), fuse the detections of each trunk and number the rows "
                    "(docs/mapping.md).")
    build.add_argument("--recording", required=True, metavar="DIR", help="recording directory or segment")
    build.add_argument("--out", required=True, metavar="FILE", help="the map to write (.geojson)")
    build.add_argument("--name", help="map name (default: the output file name)")
    build.add_argument("--frame-from", metavar="MAP", help="use this map's metric frame (default: the UTM zone of "
                                                           "the first fix)")
    build.add_argument("--truth", metavar="MAP", help="a true map (simulated drives): print how the built map "
                                                      "compares with it")
    build.add_argument("--plot", metavar="PNG", help="with --truth: draw the built map's errors")
    _add_drive_options(build)
    build.set_defaults(func=_build)

    update = sub.add_parser(
        "update", help="re-estimate a map's widths and positions from a later drive",
        description="Trunks seen again get the drive's width and a refined position; trees driven past but not "
                    "seen are reported missing, unmapped trunks new; objects not driven past are left as they are.")
    update.add_argument("--map", required=True, metavar="OLD", help="the map to update (.geojson)")
    update.add_argument("--recording", required=True, metavar="DIR", help="the later drive's recording")
    update.add_argument("--out", metavar="FILE", help="where the updated map goes")
    update.add_argument("--in-place", action="store_true", help="replace OLD itself (atomically) instead of --out")
    update.add_argument("--drop-missing", action="store_true",
                        help="remove the objects reported missing (default: keep them, flagged missing)")
    _add_drive_options(update)
    update.set_defaults(func=_update)

    compare = sub.add_parser("compare", help="score a built map against the true map",
                             description="Trees found, spurious entries, position and width errors "
                                         "(docs/mapping.md).")
    compare.add_argument("built", help="the built map")
    compare.add_argument("truth", help="the true map")
    compare.add_argument("--recording", metavar="DIR",
                         help="the drive the map was built from: count only the trees it drove past")
    compare.add_argument("--config", metavar="TOML", help="appliance config (default: the recording's)")
    compare.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    compare.add_argument("--plot", metavar="PNG", help="draw the built map's errors")
    compare.set_defaults(func=_compare)


def _origin(args):
    if (args.origin_lat is None) != (args.origin_lon is None):
        from seetree_appliance.errors import SeeTreeError

        raise SeeTreeError("give both --origin-lat and --origin-lon, or neither.")
    if args.origin_lat is None:
        return None
    from seetree_appliance.orchard.importers import LocalOrigin

    return LocalOrigin(args.origin_lat, args.origin_lon)


def _load(args):
    from seetree_appliance.orchard.importers import load_any

    return load_any(args.map, _origin(args))


def _info(args) -> int:
    from seetree_appliance.orchard.validate import summarize_map

    summary = summarize_map(_load(args))
    summary["file"] = args.map
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(format_summary(summary))
    return 0


def format_summary(s: dict) -> str:
    def mm(stats: dict | None) -> str:
        if not stats:
            return "none"
        return (f"min {stats['min_mm']:.1f} / median {stats['median_mm']:.1f} / "
                f"mean {stats['mean_mm']:.1f} / max {stats['max_mm']:.1f} mm")

    b, g, f = s["bounds_m"], s["geometry"], s["frame"]
    rows = s["row_numbers"]
    row_range = f"{rows[0]}..{rows[-1]}" if rows else "-"
    lines = [
        f"map {s['file']} ({s['name']})",
        f"  objects  {s['objects']}: {s['trees']} trees, {s['posts']} posts, {len(rows)} rows "
        f"({row_range}), {s['test_trees']} test trees, {s['with_ground_truth']} with ground truth",
        f"  bounds   x {b['min_x']:.2f}..{b['max_x']:.2f} m, y {b['min_y']:.2f}..{b['max_y']:.2f} m "
        f"({b['max_x'] - b['min_x']:.1f} m x {b['max_y'] - b['min_y']:.1f} m, map frame)",
        "  rows     " + (
            f"heading {g['row_heading_deg']:.1f} deg CCW from grid east, row spacing "
            f"{g['row_spacing_m']:.2f} m, tree spacing {g['tree_spacing_m']:.2f} m, "
            f"length {g['row_length_m']:.1f} m (medians)"
            if g["row_spacing_m"] is not None else "fewer than two rows: no spacing"),
        f"  widths   trees {mm(s['tree_width'])}",
        f"           posts {mm(s['post_width'])}",
        f"  frame    {f['kind']} {f['crs']}, origin E {f['origin_e_m']:.3f} m N {f['origin_n_m']:.3f} m",
    ]
    return "\n".join(lines)


def _validate(args) -> int:
    m = _load(args)
    print(f"OK: {args.map}: {len(m)} objects ({int((~m.is_post).sum())} trees, "
          f"{int(m.is_post.sum())} posts) in {len(m.row_numbers)} row{'s' if len(m.row_numbers) != 1 else ''}")
    return 0


def _convert(args) -> int:
    from seetree_appliance.orchard.importers import load_any, save_any

    m = load_any(args.src, _origin(args))
    if args.frame_from:
        m = m.with_frame(load_any(args.frame_from).frame)
    kind = save_any(m, args.out)
    print(f"wrote {args.out} ({kind}): {len(m)} objects from {args.src}")
    return 0


def _recipe_from_args(args):
    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.orchard.generate import OrchardRecipe

    given = {name: getattr(args, name) for name, _, _ in RECIPE_OPTIONS
             if getattr(args, name) is not None}
    if "test_row_indices" in given:
        text = given["test_row_indices"].strip()
        try:
            given["test_row_indices"] = tuple(int(p) for p in text.split(",") if p.strip())
        except ValueError:
            raise SeeTreeError(f"--test-row-indices must be comma-separated integers (got {text!r}).") \
                from None
    return OrchardRecipe(**given)


def _generate(args) -> int:
    from pathlib import Path

    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.orchard.generate import generate_orchard
    from seetree_appliance.orchard.importers import save_any

    recipe = _recipe_from_args(args)
    if args.print_recipe:
        print(json.dumps(recipe.to_dict(), indent=2))
        return 0
    if not args.out:
        raise SeeTreeError("map generate needs --out FILE (.geojson, .json or .csv).")
    m = generate_orchard(recipe, name=args.name or Path(args.out).stem)
    save_any(m, args.out)
    print(f"wrote {args.out}: {len(m)} objects ({int((~m.is_post).sum())} trees, "
          f"{int(m.is_post.sum())} posts) in {len(m.row_numbers)} rows, seed {recipe.seed}")
    return 0


# ---------------------------------------------------------------- build / update / compare

def _add_drive_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="TOML", help="appliance config of the drive (default: the one recorded "
                                                    "with it); its [mapping] section tunes the builder")
    p.add_argument("--model", help="ONNX segmentation model (default: the config's [perception] model)")
    p.add_argument("--providers", help="onnxruntime providers, comma-separated (default: the config's)")
    p.add_argument("--workers", type=int, default=1, help="processes running perception (default 1)")
    p.add_argument("--json", metavar="FILE", help="write the report as JSON")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")


def _check_out(path: str, force: bool, flag: str = "--out") -> None:
    from pathlib import Path

    from seetree_appliance.errors import SeeTreeError

    if Path(path).is_dir():
        raise SeeTreeError(f"{flag} {path} is a directory; give the map file to write (.geojson).")
    if Path(path).exists() and not force:
        raise SeeTreeError(f"{flag} {path} exists; give a new file, or --force to replace it.")


def _drive_args(args):
    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.mapping.build import read_drive

    if args.workers < 1:
        raise SeeTreeError(f"--workers must be >= 1 (got {args.workers})")
    providers = tuple(p.strip() for p in args.providers.split(",") if p.strip()) if args.providers else None
    return read_drive(args.recording, args.config), providers


def _frames_bar(drive, desc: str):
    from tqdm import tqdm

    from seetree_appliance.mapping.build import recorded_frame_count

    return tqdm(total=recorded_frame_count(drive.path), desc=desc, unit="frame")


def _write_json(path: str, data: dict) -> None:
    from seetree_appliance.orchard.geojson_io import atomic_write_text

    atomic_write_text(path, json.dumps(data, indent=2, default=str) + "\n")


def _build(args) -> int:
    import time
    from pathlib import Path

    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.mapping.build import build_map
    from seetree_appliance.orchard.geojson_io import load_map, save_map

    _check_out(args.out, args.force)
    if args.plot and not args.truth:
        raise SeeTreeError("--plot draws the errors against a true map: add --truth MAP.")
    frame = load_map(args.frame_from).frame if args.frame_from else None
    truth = load_map(args.truth) if args.truth else None
    started = time.monotonic()
    drive, providers = _drive_args(args)
    with _frames_bar(drive, "perception") as bar:
        result = build_map(drive, name=args.name or Path(args.out).stem, frame=frame, workers=args.workers,
                           model_path=args.model, providers=providers, progress=bar.update)
    save_map(result.map, args.out)
    r = result.report
    elapsed = time.monotonic() - started
    r["wall_s"] = round(elapsed, 1)
    print(f"wrote {args.out}: {r['objects']} objects ({r['trees']} trees, {r['posts']} posts) in {r['rows']} rows, "
          f"{r['review']} flagged for review; from {r['frames_used']} of {r['frames_recorded']} frames "
          f"({r['detections']} detections, {r['frames_without_pose']} frames without an RTK pose) in {elapsed:.0f} s")
    for session, off in r["heading_offset_deg"].items():
        print(f"  IMU heading offset against the RTK track ({session}): " + (
            f"median {off['median']:+.2f} deg ({off['min']:+.2f}..{off['max']:+.2f}), heading SD "
            f"{off['heading_sd']:.2f} deg" if off["aligned_fixes"] else
            "not estimated (no straight driving with RTK, or [mapping] align_heading off): the IMU heading as "
            "recorded, trunks may be off by centimetres"))
    if truth is not None:
        from seetree_appliance.mapping.build import driven_past
        from seetree_appliance.mapping.compare import compare_maps, format_comparison

        area = driven_past(truth.with_frame(result.map.frame), result.camera_xy_m, result.camera_yaw_rad,
                           result.frame_info, drive.config)
        comparison = compare_maps(result.map, truth, area)
        r["comparison"] = comparison
        print(f"against {args.truth}:")
        print("  " + format_comparison(comparison).replace("\n", "\n  "))
        if args.plot:
            from seetree_appliance.mapping.plots import plot_comparison

            plot_comparison(result.map, truth, args.plot, area,
                            title=f"{args.out} against {args.truth}")
            print(f"wrote {args.plot}")
    if args.json:
        _write_json(args.json, r)
        print(f"wrote {args.json}")
    return 0


def _update(args) -> int:
    import os

    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.mapping.update import format_update, update_map
    from seetree_appliance.orchard.geojson_io import load_map, save_map

    if args.in_place == bool(args.out):
        raise SeeTreeError("map update writes the updated map to --out FILE (or, with --in-place, over --map); "
                           "give exactly one of them.")
    out = args.map if args.in_place else args.out
    if not args.in_place:
        if os.path.exists(out) and os.path.samefile(out, args.map):
            raise SeeTreeError(f"--out {out} is the map being updated; give another file, or --in-place to "
                               "replace it.")
        _check_out(out, args.force)
    old = load_map(args.map)
    drive, providers = _drive_args(args)
    with _frames_bar(drive, "perception") as bar:
        result = update_map(old, drive, drop_missing=args.drop_missing, workers=args.workers,
                            model_path=args.model, providers=providers, progress=bar.update)
    save_map(result.map, out)
    print(format_update(result, args.map, args.recording))
    print(f"wrote {out}: {len(result.map)} objects")
    if args.json:
        _write_json(args.json, {**result.report, "changes": result.changes, "map": args.map, "out": out})
        print(f"wrote {args.json}")
    return 0


def _compare(args) -> int:
    from seetree_appliance.mapping.compare import compare_maps, format_comparison
    from seetree_appliance.orchard.geojson_io import load_map

    built, truth = load_map(args.built), load_map(args.truth)
    area = None
    if args.recording:
        from seetree_appliance.mapping.build import coverage_of_drive, read_drive

        area = coverage_of_drive(read_drive(args.recording, args.config), truth)
    comparison = compare_maps(built, truth, area)
    driven = f" (trees driven past in {args.recording})" if area is not None else ""
    print(f"{args.built} against {args.truth}{driven}")
    print(format_comparison(comparison))
    if args.plot:
        from seetree_appliance.mapping.plots import plot_comparison

        plot_comparison(built, truth, args.plot, area, title=f"{args.built} against {args.truth}")
        print(f"wrote {args.plot}")
    if args.json:
        _write_json(args.json, comparison)
        print(f"wrote {args.json}")
    return 0
