"""[display] The tablet pages: the pairing token and the camera view's rate."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from seetree_appliance import tomlschema
from seetree_appliance.outputs import settings_from_mapping

_key = tomlschema.key


@dataclass(frozen=True)
class DisplaySettings:
    """[display] The pages served with the JSON status ([http_output] host and port)."""

    enabled: bool = _key(True, doc="serve the tablet pages at all")
    token: str = _key("", doc="pairing token the controls need; empty: a new random one at every start, "
                              "printed on the console and in the log")
    camera_max_fps: float = _key(5.0, unit="1/s", lo=0.2, hi=30.0,
                                 doc="most camera pictures (JPEG with the detections) made per second")
    jpeg_quality: int = _key(70, lo=10, hi=100, doc="JPEG quality of the camera picture")
    tuning_dataset: str = _key("", doc="dataset the tuning page opens (the layout of `seetree sim dataset`); "
                                       "empty: load one from the page")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<dict>") -> "DisplaySettings":
        return settings_from_mapping(cls, "display", data, source)

    def check(self, source: str) -> None:
        """Nothing across keys to check."""
