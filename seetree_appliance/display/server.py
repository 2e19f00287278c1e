"""The live view and its controls, on the appliance's HTTP server.

    display = Display(ctx, DisplaySettings())
    display.register(http_server)        # routes below; tuning.py and test_mode.py add theirs
    display.announce(print)              # the pairing token, once, on the console and in the log

Pages (every asset from static/, nothing from the network):
- GET /            the live view: map, particles, estimate, GNSS fixes, camera, row and tree, health
- GET /tuning      the trunk-width tuning page (display/tuning.py)
- GET /testmode    the filter test mode (display/test_mode.py)

Read-only API (no token): GET /api/map, /api/camera.jpg, /api/gnss, /api/params, and the
status server's /api/status and /api/stream (`?particles=1` adds the particle sample).

Controls (the pairing token, web.TokenAuth; 401 without, 403 wrong), all POST with a JSON body:
- /api/auth/check        {}: 200 when the token is right (the pages' "pair" button)
- /api/control/reset     {}: drop the filter; the next frame starts it by the start policy
- /api/control/stop      {}: stop stepping the filter (the estimate stays, marked paused)
- /api/control/start     {}: step it again
- /api/control/start_area {"centre_x_m", "centre_y_m", "width_m", "height_m", "rotation_rad"?}:
                         re-initialise over that rectangle (map frame), headings both ways
- /api/control/odometry  {"source": "wheel" | "wheel_imu" | "gnss" | "visual"}
- /api/control/params    {"trunk.range_sd_m": 0.2, ...}: localization.params.TUNABLE_PARAMS
Every control goes through the filter loop's command queue and is applied between frames.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np

from seetree_appliance.display.context import DisplayContext
from seetree_appliance.display.settings import DisplaySettings
from seetree_appliance.display.web import read_json, static_response, static_route
from seetree_appliance.outputs.status_http import HttpError, Request, Response, json_response

logger = logging.getLogger("seetree.display")

MAX_AREA_SIDE_M = 500.0
MIN_AREA_SIDE_M = 0.5


class Display:
    def __init__(self, ctx: DisplayContext, settings: DisplaySettings | None = None) -> None:
        self.ctx = ctx
        self.settings = settings or DisplaySettings()
        self._map_json = _map_payload(ctx.orchard_map)
        self._jpeg_lock = threading.Lock()
        self._jpeg: tuple[int, float, bytes] | None = None  # (frame number, made at, bytes)
        self.extensions: dict[str, Any] = {}

    def register(self, server) -> "Display":
        add = server.add_route
        add("/", lambda r: static_response("live.html"))
        add("/static/", static_route, prefix=True)
        add("/api/map", lambda r: json_response(self._map_json, headers={"Cache-Control": "no-cache"}))
        add("/api/camera.jpg", self._camera)
        add("/api/gnss", self._gnss)
        add("/api/params", self._params)
        add("/api/auth/check", self._auth_check, ("POST",))
        for name in ("reset", "stop", "start", "start_area", "odometry", "params"):
            add(f"/api/control/{name}", self._control(name), ("POST",))
        from seetree_appliance.display import test_mode, tuning

        self.extensions["tuning"] = tuning.register(server, self.ctx, self.settings.tuning_dataset or None)
        self.extensions["test_mode"] = test_mode.register(server, self.ctx)
        return self

    def close(self) -> None:
        """Stop what the pages started (a filter test in its thread, a tuning run)."""
        for name, ext in self.extensions.items():
            close = getattr(ext, "close", None)
            if close is not None:
                try:
                    close()
                except Exception:  # noqa: BLE001 -- shutting down: report, stop the rest
                    logger.exception("display: closing %s failed", name)

    def announce(self, emit=None) -> None:
        """Say the pairing token (console and log): a generated one changes at every start."""
        auth = self.ctx.auth
        where = "made for this run" if auth.generated else "from [display] token"
        line = f"display pairing token ({where}): {auth.token}"
        logger.warning(line)
        if emit is not None:
            emit(line)

    # -- read-only ------------------------------------------------------------------------------
    def _camera(self, request: Request) -> Response:
        import cv2

        from seetree_appliance.perception.width.visualize import visualize_step

        latest = getattr(self.ctx.perception, "latest", None)
        if latest is None:
            raise HttpError(503, "no camera frame yet", {"Retry-After": "1"})
        frame, result = latest
        with self._jpeg_lock:
            now = time.monotonic()
            cached = self._jpeg
            fresh = cached is not None and (cached[0] == frame.frame_number
                                            or now - cached[1] < 1.0 / self.settings.camera_max_fps)
            if not fresh:
                name = "width" if any(s.name == "width" for s in result.steps) else result.steps[-1].name
                rgb = visualize_step(result, name, frame.rgb, frame.depth_mm)
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                       [cv2.IMWRITE_JPEG_QUALITY, self.settings.jpeg_quality])
                if not ok:
                    raise HttpError(500, "could not encode the camera picture")
                cached = self._jpeg = (frame.frame_number, now, buf.tobytes())
        widths = ";".join(f"{t.width_m * 1000:.0f}" for t in result.trunks)
        return Response(200, cached[2], "image/jpeg", {"Cache-Control": "no-store", "X-Frame-Number": str(cached[0]),
                                                       "X-Trunk-Widths-mm": widths})

    def _gnss(self, request: Request) -> Response:
        """The recent GNSS fixes in the map frame (the filter loop's last 20 s)."""
        owner = self.ctx.owner
        fixes = [] if owner is None else [[round(x, 3), round(y, 3)] for _, x, y in list(owner.odometry._gnss)]
        return json_response({"fixes_xy_m": fixes}, headers={"Cache-Control": "no-store"})

    def _params(self, request: Request) -> Response:
        from seetree_appliance.localization.params import TUNABLE_PARAMS, FilterParams, with_overrides

        owner = self.ctx.owner
        overrides = dict(owner.param_overrides) if owner is not None else {}
        pf = getattr(owner, "pf", None)
        current = pf.params if pf is not None else with_overrides(FilterParams(), overrides)
        out = []
        for name, (lo, hi, unit, doc) in TUNABLE_PARAMS.items():
            group, field_name = name.split(".")
            out.append({"name": name, "value": getattr(getattr(current, group), field_name), "min": lo, "max": hi,
                        "unit": unit, "doc": doc, "overridden": name in overrides})
        return json_response({"params": out, "odometry": getattr(owner, "configured_source", None),
                              "paused": bool(getattr(owner, "paused", False))})

    # -- controls -------------------------------------------------------------------------------
    def _auth_check(self, request: Request) -> Response:
        self.ctx.auth.require(request)
        return json_response({"ok": True})

    def _control(self, name: str):
        def handler(request: Request) -> Response:
            self.ctx.auth.require(request)
            owner = self.ctx.owner
            if owner is None:
                raise HttpError(503, "no filter loop to control (the appliance is not localizing)")
            body = read_json(request) if request.body else {}
            command = getattr(self, f"_cmd_{name}")(body)
            owner.commands.put(command)
            logger.info("display: %s %s", name, body or "")
            return json_response({"ok": True, "queued": command.kind})

        return handler

    def _cmd_reset(self, body: dict):
        from seetree_appliance.runtime.owner import Command

        return Command("reset")

    def _cmd_stop(self, body: dict):
        from seetree_appliance.runtime.owner import Command

        return Command("pause")

    def _cmd_start(self, body: dict):
        from seetree_appliance.runtime.owner import Command

        return Command("resume")

    def _cmd_odometry(self, body: dict):
        from seetree_appliance.odometry.increments import ODOMETRY_SOURCES
        from seetree_appliance.runtime.owner import Command

        source = body.get("source")
        if source not in ODOMETRY_SOURCES:
            raise HttpError(400, f"field 'source' must be one of {', '.join(ODOMETRY_SOURCES)} (got {source!r})")
        needs = {"wheel": ("wheel",), "wheel_imu": ("wheel", "imu"), "gnss": ("gnss", "imu"), "visual": ("imu",)}
        sensors = set(getattr(self.ctx.owner, "sensor_queues", {})) | {"camera"}
        missing = [n for n in needs[source] if n not in sensors]
        if missing:
            raise HttpError(400, f"odometry {source} needs {', '.join(missing)}, which this appliance does not have")
        if source == "visual" and getattr(self.ctx.config.perception, "visual_odometry", "none") == "none":
            raise HttpError(400, "odometry visual needs [perception] visual_odometry = orb or sift in the config")
        return Command("odometry", source)

    def _cmd_params(self, body: dict):
        from seetree_appliance.localization.params import FilterParams, with_overrides
        from seetree_appliance.runtime.owner import Command

        if not body:
            raise HttpError(400, "send the parameters to change, e.g. {\"trunk.range_sd_m\": 0.2}")
        try:
            with_overrides(FilterParams(), body)
        except ValueError as exc:
            raise HttpError(400, str(exc)) from None
        return Command("params", dict(body))

    def _cmd_start_area(self, body: dict):
        from seetree_appliance.localization.params import StartArea
        from seetree_appliance.runtime.owner import Command

        data = read_json_fields(body, ("centre_x_m", "centre_y_m", "width_m", "height_m"))
        rotation = body.get("rotation_rad", 0.0)
        if isinstance(rotation, bool) or not isinstance(rotation, (int, float)) or not math.isfinite(rotation):
            raise HttpError(400, "field 'rotation_rad' must be a number")
        for key in ("width_m", "height_m"):
            if not MIN_AREA_SIDE_M <= data[key] <= MAX_AREA_SIDE_M:
                raise HttpError(400, f"field {key!r} must be between {MIN_AREA_SIDE_M:g} and {MAX_AREA_SIDE_M:g} m "
                                     f"(got {data[key]:g})")
        x0, y0, x1, y1 = self.ctx.orchard_map.bounds_m()
        margin = 20.0
        if not (x0 - margin <= data["centre_x_m"] <= x1 + margin and y0 - margin <= data["centre_y_m"] <= y1 + margin):
            raise HttpError(400, f"the start area's centre ({data['centre_x_m']:.1f}, {data['centre_y_m']:.1f}) m is "
                                 f"outside the map ({x0:.0f}..{x1:.0f}, {y0:.0f}..{y1:.0f}) m")
        r = float(rotation)
        area = StartArea(data["centre_x_m"], data["centre_y_m"], data["width_m"], data["height_m"], r, r,
                         math.radians(10.0), True)
        return Command("start_area", area)


def read_json_fields(body: dict, names: tuple[str, ...]) -> dict[str, float]:
    out = {}
    for name in names:
        v = body.get(name)
        if v is None:
            raise HttpError(400, f"field {name!r} is missing")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise HttpError(400, f"field {name!r} must be a number (got {v!r})")
        out[name] = float(v)
    return out


def _map_payload(orchard_map) -> dict[str, Any]:
    xy = orchard_map.xy_m
    objs = orchard_map.objects
    trees, posts = [], []
    for (x, y), o in zip(xy.tolist(), objs):
        item = [round(x, 3), round(y, 3), o.id, o.row, round(o.width_m, 4), bool(o.test_tree)]
        (posts if o.kind == "post" else trees).append(item)
    rows = []
    for r in orchard_map.row_numbers:
        sel = xy[orchard_map.rows == r]
        end = sel[np.argmin(sel @ np.array([1.0, 0.0]) + sel @ np.array([0.0, 1.0]) * 1e-3)]
        rows.append({"row": int(r), "label_xy_m": [round(float(end[0]), 2), round(float(end[1]), 2)]})
    x0, y0, x1, y1 = orchard_map.bounds_m()
    return {"name": orchard_map.name, "bounds_m": [x0, y0, x1, y1], "trees": trees, "posts": posts, "rows": rows,
            "fields": ["x_m", "y_m", "id", "row", "width_m", "test_tree"]}
