"""Model classes -> the roles the filter knows: "trunk", "post", or "ignored" (dropped).

Class names come from the model's metadata when it has them (Ultralytics writes a `names`
entry such as "{0: 'trunk', 1: 'post'}" into the ONNX metadata_props), else from defaults
for the project's own three-class head. Each class is then looked up in the configured
class map: by id first, then by name; a class already named "trunk" or "post" maps to
itself. Anything else must be mapped explicitly, so a renamed trunk class cannot be
dropped without anyone noticing.
"""

from __future__ import annotations

import ast
import logging
from collections.abc import Mapping

from seetree_appliance.errors import ModelError

logger = logging.getLogger("seetree.perception")

SEMANTIC_DEFAULT_NAMES = ("background", "trunk", "post")
SELF_MAPPED = ("trunk", "post")


def parse_names_metadata(text: str, model_path: str) -> dict[int, str]:
    """Ultralytics' `names` metadata string -> {class id: name}."""
    try:
        names = ast.literal_eval(text)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        names = None
    if isinstance(names, (list, tuple)):
        names = dict(enumerate(names))
    if (not isinstance(names, dict)
            or not all(isinstance(k, int) and not isinstance(k, bool) and isinstance(v, str)
                       for k, v in names.items())):
        raise ModelError(model_path, f"its metadata entry 'names' is not a dict of class ids to names "
                         f"(got {text[:80]!r})",
                         hint="Re-export it, or remove the entry so the class map alone names the classes.")
    return names


def class_names(metadata: Mapping[str, str], num_classes: int, *, semantic: bool,
                model_path: str) -> dict[int, str | None]:
    """{class id: name or None} for ids 0..num_classes-1."""
    if "names" in metadata:
        names = parse_names_metadata(metadata["names"], model_path)
        if sorted(names) != list(range(num_classes)):
            raise ModelError(model_path, f"its metadata names classes {sorted(names)}, but its output has "
                             f"{num_classes} classes (ids 0..{num_classes - 1})",
                             hint="The export is inconsistent; re-export the model.")
        return dict(names)
    if semantic and num_classes == len(SEMANTIC_DEFAULT_NAMES):
        return dict(enumerate(SEMANTIC_DEFAULT_NAMES))
    return {i: None for i in range(num_classes)}


def resolve_roles(names: Mapping[int, str | None], class_map: Mapping[int | str, str], *,
                  background_id: int | None, model_path: str) -> dict[int, str]:
    """{class id: "trunk" | "post" | "ignored"}; `background_id` is ignored unless mapped."""
    roles: dict[int, str] = {}
    for class_id, name in sorted(names.items()):
        if class_id in class_map:
            roles[class_id] = class_map[class_id]
        elif name is not None and name in class_map:
            roles[class_id] = class_map[name]
        elif name in SELF_MAPPED:
            roles[class_id] = name
        elif class_id == background_id:
            roles[class_id] = "ignored"
        else:
            label = f"{name!r}" if name is not None else "(unnamed: the model has no 'names' metadata)"
            raise ModelError(model_path, f"model class {class_id} {label} has no entry in the class map",
                             hint=f"Add class_map entry {class_id} (or its name) -> "
                             "\"trunk\", \"post\" or \"ignored\".")
    unused = [k for k in class_map if k not in names and k not in names.values()]
    if unused:
        logger.warning("class map entries %s match no class of %s (classes: %s)", unused, model_path, dict(names))
    if not any(role != "ignored" for role in roles.values()):
        raise ModelError(model_path, f"every class is mapped to \"ignored\" ({dict(names)}), "
                         "so it would never detect anything",
                         hint="Map the trunk class to \"trunk\" in the class map.")
    return roles
