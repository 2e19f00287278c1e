"""What the display's routes read and drive."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from seetree_appliance.display.web import TokenAuth
from seetree_appliance.runtime.status import StatusHub


@dataclass
class DisplayContext:
    hub: StatusHub  # the published snapshots (read-only for the pages)
    orchard_map: Any  # orchard.model.OrchardMap
    config: Any  # config.AppConfig the appliance runs with
    config_path: str | None  # its file (the tuning page saves parameters into it); None: not savable
    auth: TokenAuth  # controls need the pairing token
    owner: Any = None  # runtime.owner.FilterOwner: commands go through owner.commands
    perception: Any = None  # runtime.perception_worker.PerceptionWorker: the latest frame and result
