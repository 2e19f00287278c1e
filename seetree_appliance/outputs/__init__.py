"""What the appliance sends out: NMEA 0183 of the estimated pose (TCP and serial, for gpsd and
autosteer) and a JSON status stream over HTTP (for the tablet). docs/outputs.md describes both.

- `nmea`         pure functions: ApplianceStatus -> GGA, RMC, VTG, HDT, GST sentences
- `nmea_server`  `NmeaServer` (TCP + optional serial) and its `NmeaSettings` ([nmea_output])
- `status_http`  `StatusHttpServer` (/api/status, /api/stream SSE, /healthz) and its
                 `HttpSettings` ([http_output])

Both servers only read snapshots from a `runtime.status.StatusHub`; neither touches the filter.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, fields
from typing import Any, TypeVar

from seetree_appliance.errors import ConfigError
from seetree_appliance.tomlschema import KeySpec, check_value, did_you_mean

T = TypeVar("T")


def listen_socket(host: str, port: int, what: str, section: str, backlog: int = 128):
    """A non-blocking listening TCP socket (IPv6 when `host` has a ':'); DeviceError when the
    address is taken or not this machine's."""
    import socket

    from seetree_appliance.errors import DeviceError

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        sock = socket.create_server((host, port), family=family, backlog=backlog)
    except OSError as exc:
        raise DeviceError(f"{what} {host}:{port}", f"cannot listen ({exc.strerror or exc})",
                          hint=f"Another program may be using the port (a second seetree?), or the address is not "
                               f"one of this machine's: set [{section}] host and port.") from None
    sock.setblocking(False)
    return sock


def key_specs(cls: type, section: str) -> dict[str, KeySpec]:
    """The `tomlschema.KeySpec` of each field of a settings dataclass declared with `tomlschema.key`."""
    specs = {}
    for f in fields(cls):
        md = f.metadata
        default = f.default if f.default is not MISSING else None
        specs[f.name] = KeySpec(section, f.name, f.type if isinstance(f.type, str) else f.type.__name__,
                                default, md.get("unit", ""), md.get("lo"), md.get("hi"), md.get("choices"),
                                md.get("doc", ""), md.get("lo_open", False))
    return specs


def check_fields(settings: Any, section: str, source: str) -> None:
    """Type, range and choices of every field, as the config loader checks them (ConfigError)."""
    for name, spec in key_specs(type(settings), section).items():
        check_value(spec, getattr(settings, name), source)


def settings_from_mapping(cls: type[T], section: str, data: Mapping[str, Any], source: str) -> T:
    """A settings dataclass from a parsed TOML table: unknown keys and bad values are ConfigErrors
    naming `source`, the section and the key; missing keys take their defaults."""
    specs = key_specs(cls, section)
    values = {name: spec.default for name, spec in specs.items()}
    for name, raw in data.items():
        if name not in specs:
            raise ConfigError(source, f"unknown key{did_you_mean(name, specs)}", section=section, key=name)
        values[name] = check_value(specs[name], raw, source)
    obj = object.__new__(cls)  # what a frozen dataclass's __init__ does, without its "<settings>" check
    for name, value in values.items():
        object.__setattr__(obj, name, value)
    obj.check(source)
    return obj
