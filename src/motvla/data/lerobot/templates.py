"""``meta/info.json``'s path templates, filled by a restricted formatter and kept inside the dataset."""

from __future__ import annotations

import logging
import os
import string
from pathlib import Path
from typing import Any

from motvla.data.lerobot.media import LeRobotDatasetError

log = logging.getLogger("motvla.data.lerobot")


# ---------------------------------------------------------------------- path templates


def fill_path_template(template: str, values: dict[str, Any], where: str) -> str:
    """``template`` (``meta/info.json``'s ``data_path`` or ``video_path``) filled with ``values`` only.

    ``str.format`` would also evaluate attribute access and indexing in a field (``{chunk_index.__class__}``,
    ``{video_key[0]}``) and look up any name given; here a field must be one of ``values`` by name, with at most a
    format spec (``{chunk_index:03d}``), and anything else is refused by name.
    """
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as e:
        raise LeRobotDatasetError(f"{where} {template!r} is not a path template: {e}") from e
    out = []
    known = ", ".join("{" + k + "}" for k in values)
    for literal, field, spec, conversion in parts:
        out.append(literal)
        if field is None:
            continue
        if not field.isidentifier():
            kind = (
                "attribute access" if "." in field else "indexing" if "[" in field else "a positional field"
            )
            raise LeRobotDatasetError(
                f"{where} {template!r} uses {kind} in the field {{{field}}}; a LeRobot path template names its "
                f"fields only ({known}), e.g. {{chunk_index:03d}}: fix the template in meta/info.json"
            )
        if field not in values:
            raise LeRobotDatasetError(
                f"{where} {template!r} uses the unknown field {{{field}}}; this dataset's version fills only "
                f"{known}: fix the template in meta/info.json"
            )
        if conversion is not None or "{" in (spec or ""):
            raise LeRobotDatasetError(
                f"{where} {template!r}: the field {{{field}}} has a conversion or a nested field; only a format "
                "spec such as :03d is allowed: fix the template in meta/info.json"
            )
        try:
            out.append(format(values[field], spec or ""))
        except (ValueError, TypeError) as e:
            raise LeRobotDatasetError(f"{where} {template!r}: the format of {{{field}}} fails: {e}") from e
    return "".join(out)


def path_inside(root: Path, rel: str, where: str) -> Path:
    """``root / rel``, refused when ``rel`` is absolute or climbs out of ``root`` (``..``).

    The check is on the normalised path, not on ``resolve()``: a dataset whose files are symlinks (the Hugging Face
    cache's ``snapshots/<rev>/`` links every file to ``../../blobs/``) is legitimate, while a template that names a
    place outside the dataset is not.
    """
    root_abs = Path(os.path.abspath(root))
    if os.path.isabs(rel):
        raise LeRobotDatasetError(
            f"{where} gives the absolute path {rel!r}; LeRobot's paths are relative to the dataset's root "
            f"{root_abs}: fix the template in meta/info.json"
        )
    full = Path(os.path.normpath(root_abs / rel))
    if not full.is_relative_to(root_abs):
        raise LeRobotDatasetError(
            f"{where} gives {rel!r}, which leads out of the dataset's root {root_abs} (to {full}); LeRobot's paths "
            "stay inside it: fix the template in meta/info.json"
        )
    return full
