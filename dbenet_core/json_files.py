"""Versioned JSON metadata files (a checkpoint's, a map's): one JSON object whose ``format`` names
its kind and whose ``version`` says which layout of it, read with every failure named."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dbenet_core.errors import InputError


def read_format_json(path: Path, format_name: str, version: int, error: type[InputError]) -> dict[str, Any]:
    """The JSON object in ``path`` whose ``format`` is ``format_name`` and ``version`` is
    ``version``; ``error`` naming the file when it cannot be read, is not valid JSON, or holds
    another format or version."""
    try:
        document = json.loads(path.read_text())
    except json.JSONDecodeError as problem:
        raise error(f"{path} is not valid JSON: {problem}") from None
    except (OSError, UnicodeDecodeError) as problem:
        raise error(f"cannot read {path}: {problem}") from None
    if not isinstance(document, dict) or document.get("format") != format_name:
        raise error(f"{path} is not a {format_name} metadata file")
    if document.get("version") != version:
        raise error(f"{path} has format version {document.get('version')}; this build reads {version}")
    return document
