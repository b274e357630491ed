"""A small registry of evaluation data set readers by name; each reader module is imported on use."""

from __future__ import annotations

from importlib import import_module
from pathlib import Path
from typing import Any

DATASETS: dict[str, tuple[str, str]] = {
    "3dmatch": ("dbenet_core.datasets.threedmatch", "ThreeDMatchTest"),
    "kitti": ("dbenet_core.datasets.kitti", "KittiSequence"),
}


def open_dataset(name: str, root: str | Path, **options: Any) -> Any:
    """Open data set ``name`` under ``root``: ``3dmatch`` -> ``ThreeDMatchTest(root, benchmark=...)``,
    ``kitti`` -> ``KittiSequence.load(root, sequence=...)``."""
    try:
        module_name, attribute = DATASETS[name]
    except KeyError:
        raise ValueError(f"unknown data set {name!r}; expected one of {sorted(DATASETS)}") from None
    reader = getattr(import_module(module_name), attribute)
    return reader.load(root, **options) if hasattr(reader, "load") else reader(root, **options)
