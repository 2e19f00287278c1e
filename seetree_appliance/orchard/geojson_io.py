"""The orchard map as GeoJSON (RFC 7946): read, check, write atomically.

A map is a plain FeatureCollection of Point features, coordinates [lon, lat] in WGS84
degrees, so QGIS and any web map open it as-is. The metric frame used by the filter travels
in a top-level foreign member "seetree" ({"name", "frame"}); readers that do not know it
ignore it. See docs/map-format.md.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from seetree_appliance.errors import MapError
from seetree_appliance.fileio import atomic_write_bytes
from seetree_appliance.orchard.frames import MapFrame
from seetree_appliance.orchard.model import MapObject, OrchardMap
from seetree_appliance.orchard.validate import (
    FieldProblem,
    Located,
    check_whole_map,
    more_problems_note,
    require_bool,
    require_int,
    require_kind,
    require_lon_lat,
    require_width_m,
)

# Properties with a meaning; anything else on a feature is kept in MapObject.extra.
KNOWN_PROPERTIES = ("id", "kind", "row", "width_m", "ground_truth_width_m", "test_tree")
# 9 decimals of a degree is ~0.1 mm on the ground: far below any trunk measurement.
COORDINATE_DECIMALS = 9
FOREIGN_MEMBER = "seetree"
# Legacy (2008 GeoJSON) crs members that still mean WGS84 lon/lat; any other crs is refused.
WGS84_CRS_NAMES = ("urn:ogc:def:crs:OGC:1.3:CRS84", "urn:ogc:def:crs:OGC::CRS84", "EPSG:4326",
                   "urn:ogc:def:crs:EPSG::4326")


# ---------------------------------------------------------------- writing

def _feature(obj: MapObject) -> dict:
    props: dict = {"id": obj.id, "kind": obj.kind, "row": obj.row, "width_m": obj.width_m,
                   "ground_truth_width_m": obj.ground_truth_width_m, "test_tree": obj.test_tree}
    for key, value in obj.extra.items():
        if key not in props:
            props[key] = value
    return {"type": "Feature",
            "geometry": {"type": "Point",
                         "coordinates": [round(obj.lon_deg, COORDINATE_DECIMALS),
                                         round(obj.lat_deg, COORDINATE_DECIMALS)]},
            "properties": props}


def map_to_geojson(orchard_map: OrchardMap) -> dict:
    """The map as a GeoJSON FeatureCollection dict (with the "seetree" frame member)."""
    return {"type": "FeatureCollection",
            FOREIGN_MEMBER: {"name": orchard_map.name, "frame": orchard_map.frame.to_dict()},
            "features": [_feature(o) for o in orchard_map.objects]}


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write via a temp file in the same directory, fsync, then rename over `path`
    (fileio.atomic_write_bytes). A crash or full disk leaves either the old file or the new one,
    never half a map. A new map is rw-r--r--: it is a shared document."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MapError(str(path), f"cannot write: {exc.strerror or exc}",
                       hint="Check the directory exists and is writable.") from None
    try:
        atomic_write_bytes(path, text.encode("utf-8"))
    except OSError as exc:
        raise MapError(str(path), f"cannot write: {exc.strerror or exc}",
                       hint="Check the disk has space and the directory is writable.") from None


def save_map(orchard_map: OrchardMap, path: str | os.PathLike) -> None:
    """Write the map as GeoJSON, atomically. One feature per line keeps git diffs readable."""
    obj = map_to_geojson(orchard_map)
    features = obj.pop("features")
    head = json.dumps(obj, ensure_ascii=False)[:-1]  # the collection without its closing brace
    try:  # NaN/Infinity are not JSON: QGIS and browsers would refuse the file.
        lines = [json.dumps(f, ensure_ascii=False, allow_nan=False) for f in features]
    except ValueError:
        raise MapError(str(path), "a property holds NaN or Infinity, which JSON cannot store",
                       hint="Replace non-finite widths or extra values before saving.") from None
    text = head + ', "features": [\n' + ",\n".join(lines) + "\n]}\n"
    atomic_write_text(path, text)


# ---------------------------------------------------------------- reading

def read_json_file(path: str | os.PathLike, what: str = "map") -> object:
    """Parse a JSON file; a missing file or bad JSON becomes a MapError with line and column."""
    path_s = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise MapError(path_s, "no such file",
                       hint=f"Check the path; `seetree map generate --out {path_s}` makes a demo map."
                       ) from None
    except IsADirectoryError:
        raise MapError(path_s, "is a directory, not a map file", hint="Give the .geojson file.") from None
    except UnicodeDecodeError:
        raise MapError(path_s, "is not UTF-8 text", hint=f"Give a GeoJSON or JSON {what} file.") from None
    except OSError as exc:
        raise MapError(path_s, f"cannot read: {exc.strerror or exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise MapError(path_s, f"not valid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}",
                       hint="Fix the file there (a trailing comma or a missing quote is usual), "
                            "or re-export it from QGIS.") from None


def _check_crs_member(path: str, obj: dict) -> None:
    crs = obj.get("crs")
    if crs is None:
        return
    name = crs.get("properties", {}).get("name") if isinstance(crs, dict) else None
    if name not in WGS84_CRS_NAMES:
        raise MapError(path, f"has a 'crs' member naming {name!r}; RFC 7946 GeoJSON is always "
                       "WGS84 longitude/latitude", field="crs",
                       hint="Reproject the layer to EPSG:4326 (QGIS: Export > Save Features As, "
                            "CRS EPSG:4326) or use the CSV importer with local x,y and an origin.")


def _frame_from_member(path: str, obj: dict) -> tuple[MapFrame | None, str | None]:
    member = obj.get(FOREIGN_MEMBER)
    if member is None:
        return None, None
    if not isinstance(member, dict):
        raise MapError(path, f"the top-level {FOREIGN_MEMBER!r} member must be an object",
                       field=FOREIGN_MEMBER, hint="Remove it to use the UTM zone of the map centre.")
    name = member.get("name")
    frame = None
    if member.get("frame") is not None:
        try:
            frame = MapFrame.from_dict(member["frame"])
            if frame.kind not in ("utm", "ltp"):
                raise ValueError(f"kind {frame.kind!r}")
            frame.to_xy(0.0, 0.0)  # builds the pyproj transformer: a bad crs fails here
        except Exception as exc:  # pyproj raises its own types; all mean "unusable frame"
            raise MapError(path, f"the metric frame is unusable ({exc})", field=f"{FOREIGN_MEMBER}.frame",
                           hint='Give {"kind": "utm"|"ltp", "crs": ..., "origin_e_m": ..., '
                                '"origin_n_m": ...} or remove the frame to use the UTM zone '
                                "of the map centre.") from None
    return frame, (str(name) if name is not None else None)


def _parse_feature(feature: object) -> MapObject:
    """One feature -> MapObject; raises FieldProblem naming the field at fault."""
    if not isinstance(feature, dict) or feature.get("type") != "Feature":
        raise FieldProblem("type", "is not a GeoJSON Feature object",
                           "Each entry of 'features' must be {\"type\": \"Feature\", ...}.")
    props = feature.get("properties")
    if not isinstance(props, dict):
        raise FieldProblem("properties", "has no properties object",
                           "Give id, kind, row and width_m properties.")
    geometry = feature.get("geometry")
    if not isinstance(geometry, dict):
        raise FieldProblem("geometry", "has no geometry", "Give a Point geometry with [lon, lat].")
    if geometry.get("type") != "Point":
        raise FieldProblem("geometry", f"geometry is a {geometry.get('type')!r}, not a Point",
                           "Each trunk or post is one Point; convert polygons to centroids in QGIS "
                           "(Vector > Geometry Tools > Centroids).")
    coords = geometry.get("coordinates")
    if not isinstance(coords, list) or len(coords) < 2:
        raise FieldProblem("coordinates", f"coordinates are missing or not [lon, lat] (got {coords!r})",
                           "Give the Point coordinates as [longitude, latitude] in degrees.")
    lon_deg, lat_deg = require_lon_lat(coords[0], coords[1])
    return MapObject(
        id=require_int(props.get("id"), "id"),
        kind=require_kind(props.get("kind")),
        row=require_int(props.get("row"), "row"),
        lon_deg=lon_deg, lat_deg=lat_deg,
        width_m=require_width_m(props.get("width_m"), "width_m"),
        ground_truth_width_m=require_width_m(props.get("ground_truth_width_m"),
                                             "ground_truth_width_m", optional=True),
        test_tree=require_bool(props.get("test_tree"), "test_tree"),
        extra={k: v for k, v in props.items() if k not in KNOWN_PROPERTIES})


def _feature_id(feature: object) -> int | None:
    try:
        value = feature["properties"]["id"]  # type: ignore[index]
    except (TypeError, KeyError):
        return None
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def map_from_geojson(obj: object, source_name: str) -> OrchardMap:
    """Check a parsed GeoJSON object and build the map; the first problem raises MapError."""
    path = source_name
    if not isinstance(obj, dict) or obj.get("type") != "FeatureCollection":
        got = obj.get("type") if isinstance(obj, dict) else type(obj).__name__
        hint = "The map must be a GeoJSON FeatureCollection of Point features."
        if isinstance(obj, list):
            hint += (" A JSON list looks like the original SeeTree map: "
                     f"`seetree map convert --in {path} --out map.geojson`.")
        raise MapError(path, f"not a GeoJSON FeatureCollection (type is {got!r})", hint=hint)
    _check_crs_member(path, obj)
    frame, name = _frame_from_member(path, obj)
    features = obj.get("features")
    if not isinstance(features, list):
        raise MapError(path, "the FeatureCollection has no 'features' list", field="features",
                       hint="Add the trees and posts as Point features.")
    located: list[Located] = []
    problems: list[tuple[int, FieldProblem]] = []
    for index, feature in enumerate(features):
        try:
            located.append(Located(_parse_feature(feature), f"feature {index}"))
        except FieldProblem as problem:
            problems.append((index, problem))

    def error_at(index: int, problem: FieldProblem, extra_note: str = "") -> MapError:
        hint = " ".join(p for p in (problem.hint, extra_note) if p)
        return MapError(path, problem.problem, feature=index, object_id=_feature_id(features[index]),
                        field=problem.field, hint=hint)

    if problems:
        index, first = problems[0]
        raise error_at(index, first, more_problems_note(len(problems) - 1))
    # Features were parsed in order without failures, so located[i] is features[i].
    check_whole_map(path, located, error_at,
                    empty_hint="Add the trees and posts as Point features, or generate a map "
                               "with `seetree map generate`.")
    # GDAL/QGIS drop the "seetree" member on export but write the layer name as "name".
    if not name and isinstance(obj.get("name"), str):
        name = obj["name"]
    name = name or Path(path).stem or "orchard"
    return OrchardMap.from_objects([item.obj for item in located], name=name, frame=frame)


def load_map(path: str | os.PathLike) -> OrchardMap:
    """Read a GeoJSON map file; any problem raises MapError naming file, feature and field."""
    return map_from_geojson(read_json_file(path), str(path))

