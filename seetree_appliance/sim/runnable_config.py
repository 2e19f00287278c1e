"""A bundled laptop config (seetree_appliance/data/configs/) made runnable from anywhere, for
the tests, the fault suite, the benchmarks and the screenshot tool.

    text = runnable_config_text(CONFIGS / "laptop-sim.toml", tmp_path, extra='[display]\\ntoken = "t"\\n')

The bundled configs name their map and model relative to the repository and write under out/.
Here every port becomes 0 (a free one, so runs never collide), every `out/...` directory and
path moves under `tmp` (keeping its last name), and the map and model become absolute.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
CONFIGS = REPO_ROOT / "seetree_appliance" / "data" / "configs"


def runnable_config_text(base: str | Path | None = None, tmp: str | Path = ".", *, free_ports: bool = True,
                         map_path: str | Path | None = None, replace: Mapping[str, str] | None = None,
                         extra: str = "") -> str:
    """`base` (default laptop-soak.toml) with free ports, its outputs under `tmp`, absolute map
    and model paths (or `map_path`), then each `replace` old -> new (the old text must be there),
    then `extra` TOML appended (sections the base does not have)."""
    base = Path(base) if base else CONFIGS / "laptop-soak.toml"
    tmp = Path(tmp)
    text = base.read_text()
    if free_ports:
        text = re.sub(r"(?m)^port = \d+", "port = 0", text)
    text = re.sub(r'(?m)^directory = "out/([^"]*)"', lambda m: f'directory = "{tmp / Path(m.group(1)).name}"', text)
    text = re.sub(r'(?m)^path = "out/([^"]*)"', lambda m: f'path = "{tmp / Path(m.group(1)).name}"', text)
    if map_path is not None:
        text = re.sub(r'(?m)^path = "maps/[^"]*"', f'path = "{Path(map_path)}"', text)
    text = text.replace('path = "maps/', f'path = "{REPO_ROOT}/maps/')
    text = text.replace('model = "models/', f'model = "{REPO_ROOT}/models/')
    for old, new in (replace or {}).items():
        if old not in text:
            raise ValueError(f"{base}: {old!r} is not in the config")
        text = text.replace(old, new)
    return text + ("\n" + extra if extra else "")
