"""Errors a user can act on. The CLI prints their message, never a traceback."""

from __future__ import annotations


class SeeTreeError(Exception):
    """Base class: the message names the file/field/line and says what to do."""

    exit_code = 2


class MapError(SeeTreeError):
    """A map file that cannot be used, with the feature and field at fault."""

    def __init__(
        self,
        path: str,
        problem: str,
        *,
        feature: int | None = None,
        object_id: int | None = None,
        field: str | None = None,
        hint: str = "",
    ) -> None:
        where = [f"map file {path}"]
        if feature is not None:
            where.append(f"feature {feature}" + (f" (id {object_id})" if object_id is not None else ""))
        if field is not None:
            where.append(f"field {field!r}")
        message = ", ".join(where) + f": {problem}."
        if hint:
            message += f" {hint}"
        super().__init__(message)
        self.path = path
        self.feature = feature
        self.object_id = object_id
        self.field = field


class ConfigError(SeeTreeError):
    """A configuration (TOML) value that is unknown, missing or out of range."""

    def __init__(self, path: str, problem: str, *, section: str | None = None, key: str | None = None) -> None:
        where = f"config file {path}"
        if section is not None:
            where += f", section [{section}]"
        if key is not None:
            where += f", key {key!r}"
        super().__init__(f"{where}: {problem}.")
        self.path = path
        self.section = section
        self.key = key


class DataError(SeeTreeError):
    """Input data (a recording, a cached run, a regimen CSV) that cannot be used."""


class ModelError(SeeTreeError):
    """A segmentation model file that is missing, not ONNX, or has outputs no decoder reads."""

    def __init__(self, path: str, problem: str, *, hint: str = "") -> None:
        message = f"model file {path}: {problem}."
        if hint:
            message += f" {hint}"
        super().__init__(message)
        self.path = path


class FrameError(SeeTreeError):
    """A camera frame the segmenter cannot use (empty, truncated, wrong channels or dtype)."""


class DeviceError(SeeTreeError):
    """A sensor that cannot be opened or stopped answering: names the device and what to check."""

    exit_code = 3

    def __init__(self, device: str, problem: str, *, hint: str = "") -> None:
        message = f"{device}: {problem}."
        if hint:
            message += f" {hint}"
        super().__init__(message)
        self.device = device
