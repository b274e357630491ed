"""Where the real third-party data lives (3DMatch, KITTI, Hilti, SICK bags; not part of the repository).

``DBENET_SHARED_DATA`` names the folder when set; otherwise it is ``shared/data`` beside the
repository (``../shared/data`` from the repository root).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

SHARED_DATA_VARIABLE = "DBENET_SHARED_DATA"
DEFAULT_SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def shared_data_folder(environ: Mapping[str, str] = os.environ) -> Path:
    """The real data folder: ``$DBENET_SHARED_DATA`` when set and not empty, else
    :data:`DEFAULT_SHARED_DATA`; whether it exists is the caller's to check."""
    return Path(environ.get(SHARED_DATA_VARIABLE) or DEFAULT_SHARED_DATA)
