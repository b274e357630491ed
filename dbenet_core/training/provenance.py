"""Provenance of a shipped model without the build machine's paths: the data and checkpoints it
came from by name and content hash (SHA-256), so that a JSON next to shipped weights says what
trained them and nothing about the folders they sat in."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

from dbenet_core.file_hashes import sha256_of_file

OUTPUT_FIELDS = ("out",)  # where the run wrote, not what it read: left out


def fingerprint(path: Path) -> dict[str, Any]:
    """``{"name", "sha256", "files"}`` of a file or a folder. A folder's hash covers every file
    under it (symbolic links followed) by relative path and content, in sorted order, so it does
    not depend on where the folder is."""
    path = Path(path)
    if path.is_file():
        return {"name": path.name, "sha256": sha256_of_file(path), "files": 1}
    if not path.is_dir():
        return {"name": path.name, "sha256": None, "files": 0}
    files = sorted(item for item in path.rglob("*") if item.is_file())
    digest = hashlib.sha256()
    for item in files:
        digest.update(item.relative_to(path).as_posix().encode() + b"\0" + sha256_of_file(item).encode() + b"\n")
    return {"name": path.name, "sha256": digest.hexdigest(), "files": len(files)}


def config_provenance(config: Any) -> dict[str, Any]:
    """A dataclass config as a JSON-safe dict in which every path becomes its :func:`fingerprint`
    and the output folder is left out."""
    values = {}
    for field in dataclasses.fields(config):
        if field.name in OUTPUT_FIELDS:
            continue
        value = getattr(config, field.name)
        if isinstance(value, Path):
            value = fingerprint(value)
        elif dataclasses.is_dataclass(value):
            value = dataclasses.asdict(value)
        values[field.name] = value
    return values
