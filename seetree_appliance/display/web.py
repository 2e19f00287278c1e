"""The display's HTTP helpers: the pairing token, JSON request bodies and the static assets.

Controls (anything that changes the appliance) need the pairing token, sent as the header
`X-SeeTree-Token: <token>` (or `Authorization: Bearer <token>`). A request without one is
refused with 401, one with a wrong token with 403; viewing needs no token. The token is the
config's `[display] token`, or, when that is empty, a random one made at start and printed on
the console and in the log (`Display.announce`).
"""

from __future__ import annotations

import hmac
import json
import math
import mimetypes
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from seetree_appliance.outputs.status_http import HttpError, Request, Response

STATIC_DIR = Path(__file__).resolve().parent / "static"
TOKEN_HEADER = "x-seetree-token"
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png",
                 ".json": "application/json; charset=utf-8", ".ico": "image/x-icon"}


class TokenAuth:
    """Checks the pairing token of a control request."""

    def __init__(self, token: str = "") -> None:
        self.generated = not token
        self.token = token or secrets.token_urlsafe(9)  # 12 characters: short enough to type on a tablet

    def given(self, request: Request) -> str | None:
        token = request.headers.get(TOKEN_HEADER)
        if token is None:
            auth = request.headers.get("authorization", "")
            if auth.lower().startswith("bearer "):
                token = auth[7:].strip()
        return token

    def require(self, request: Request) -> None:
        """HttpError 401 without a token, 403 with a wrong one; returns when it is right."""
        token = self.given(request)
        if not token:
            raise HttpError(401, "this control needs the pairing token (shown on the appliance's console and log, "
                                 "or [display] token in its config): send it as the X-SeeTree-Token header",
                            {"WWW-Authenticate": 'Bearer realm="seetree"'})
        if not hmac.compare_digest(token.encode(), self.token.encode()):
            raise HttpError(403, "wrong pairing token")


def read_json(request: Request, required: Mapping[str, type | tuple[type, ...]] | None = None) -> dict[str, Any]:
    """The request body as a JSON object; HttpError 400 naming what is wrong (not JSON, not an
    object, a required field missing or of the wrong type)."""
    if not request.body:
        raise HttpError(400, "the request needs a JSON body")
    try:
        data = json.loads(request.body.decode("utf-8"), parse_constant=_no_constant, parse_float=_finite_float)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HttpError(400, f"the body is not JSON ({exc})") from None
    except _NotFinite as exc:
        raise HttpError(400, f"the body is not JSON ({exc})") from None
    except RecursionError:  # (the body limit still lets through a few thousand nested brackets)
        raise HttpError(400, "the body is not JSON the appliance reads (nested too deeply)") from None
    if not isinstance(data, dict):
        raise HttpError(400, "the body must be a JSON object")
    for name, kind in (required or {}).items():
        if name not in data:
            raise HttpError(400, f"field {name!r} is missing")
        value = data[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            continue
        if isinstance(value, bool) and bool not in kinds:
            raise HttpError(400, f"field {name!r} must be {' or '.join(k.__name__ for k in kinds)}, not a boolean")
        if not isinstance(value, kinds):
            raise HttpError(400, f"field {name!r} must be {' or '.join(k.__name__ for k in kinds)} "
                                 f"(got {type(value).__name__})")
    return data


def static_response(name: str) -> Response:
    """One file of static/ (no directories, no dot files, no symbolic links: nothing outside
    static/ is ever served): 404 when there is none."""
    if not name or "/" in name or "\\" in name or "\x00" in name or name.startswith("."):
        raise HttpError(404, f"no such asset: {name}")
    path = STATIC_DIR / name
    if path.is_symlink() or not path.is_file() or path.resolve().parent != STATIC_DIR.resolve():
        raise HttpError(404, f"no such asset: {name}")
    ctype = CONTENT_TYPES.get(path.suffix, mimetypes.guess_type(path.name)[0] or "application/octet-stream")
    return Response(200, path.read_bytes(), ctype, {"Cache-Control": "no-cache"})


class _NotFinite(ValueError):
    pass


def _no_constant(name: str) -> Any:
    raise _NotFinite(f"{name} is not a JSON number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _NotFinite(f"{text} is out of range")
    return value


def static_route(request: Request) -> Response:
    """GET /static/<name>."""
    return static_response(request.path[len("/static/"):])
