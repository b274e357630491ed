"""The submap description cache beside a map: ``submaps.npz`` (arrays only, read with
``allow_pickle=False``) and ``submaps.json`` (the key and a summary).

The key (:func:`cache_key`) holds everything the description depends on: the SHA-256 of map.pcd
and of trajectory_tum.txt (the keyframes), of the model's weights and metadata files (the
``dbenet`` descriptor; its JSON holds the FPFH weight), the config values that change the
description (the voxel section, the descriptor section but its thread count, the seed of the
subsampling), the layout and the package version. A cache whose key differs, or that cannot be
read, is a miss: the caller recomputes and overwrites it.

npz arrays: ``poses`` [S, 4, 4] float64 (T_map_submap), ``radii`` [S], ``stamps_ns`` [S] int64
(-1: none), ``num_points`` [S], ``offsets`` [S + 1] (submap i owns rows ``offsets[i]:offsets[i+1]``),
``keypoints`` [K, 3] float64 (submap frames), ``descriptors`` [K, D] float32, ``seconds`` [S]
(describing each), ``key_sha256`` (the digest of the key, tying the npz to its JSON).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from dbenet_core import __version__
from dbenet_core.config import RegistrationConfig
from dbenet_core.features import Features
from dbenet_core.file_hashes import sha256_of_file
from dbenet_core.localization.map_files import TRAJECTORY_TUM, PriorMap
from dbenet_core.localization.submaps import Submap, SubmapLayout

CACHE_NPZ, CACHE_JSON = "submaps.npz", "submaps.json"
CACHE_FORMAT = "dbenet-submaps"
CACHE_VERSION = 1
NO_STAMP = -1
logger = logging.getLogger(__name__)


def cache_key(prior_map: PriorMap, config: RegistrationConfig, layout: SubmapLayout) -> dict[str, Any]:
    """What the description of ``prior_map``'s submaps depends on, as a JSON-safe dict."""
    descriptor = dataclasses.asdict(config.descriptor)
    descriptor.pop("threads")
    trajectory = prior_map.path.parent / TRAJECTORY_TUM
    return {
        "format": CACHE_FORMAT, "version": CACHE_VERSION, "dbenet_version": __version__,
        "map_sha256": prior_map.sha256,
        "trajectory_sha256": sha256_of_file(trajectory) if trajectory.is_file() else None,
        "model_sha256": _model_digests(config),
        "voxel": dataclasses.asdict(config.voxel), "descriptor": descriptor, "seed": config.match.seed,
        "layout": dataclasses.asdict(layout),
    }


def _model_digests(config: RegistrationConfig) -> dict[str, str] | None:
    """SHA-256 of the weights and metadata files of the network, None for a descriptor without one."""
    if config.descriptor.name != "dbenet":
        return None
    from dbenet_core.checkpoints import model_files

    weights, metadata = model_files(config.descriptor.model)
    return {"weights": sha256_of_file(weights), "metadata": sha256_of_file(metadata)}


def _digest(key: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def load_submaps(cache_dir: Path, key: dict[str, Any]) -> list[Submap] | None:
    """The submaps cached in ``cache_dir`` under ``key``, or None (a miss: no cache, another key, or
    a cache that cannot be read, which is logged)."""
    json_path, npz_path = cache_dir / CACHE_JSON, cache_dir / CACHE_NPZ
    try:
        summary = json.loads(json_path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        logger.warning("%s cannot be read (%s): describing the submaps again", json_path, error)
        return None
    if not isinstance(summary, dict) or summary.get("key") != key:
        return None
    try:
        with np.load(npz_path, allow_pickle=False) as arrays:
            if str(arrays["key_sha256"]) != _digest(key):
                return None
            return _submaps_of(dict(arrays))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as error:
        logger.warning("%s cannot be read (%s): describing the submaps again", npz_path, error)
        return None


def _submaps_of(arrays: dict[str, np.ndarray]) -> list[Submap]:
    offsets, seconds = arrays["offsets"], arrays["seconds"]
    submaps = []
    for index, (pose, radius, stamp, count) in enumerate(zip(arrays["poses"], arrays["radii"], arrays["stamps_ns"],
                                                             arrays["num_points"])):
        rows = slice(int(offsets[index]), int(offsets[index + 1]))
        features = Features(arrays["keypoints"][rows], arrays["descriptors"][rows], {"cached": float(seconds[index])})
        submaps.append(Submap(index, pose, float(radius), None if stamp == NO_STAMP else int(stamp), int(count),
                              features))
    return submaps


def save_submaps(cache_dir: Path, key: dict[str, Any], submaps: list[Submap], summary: dict[str, Any]) -> bool:
    """Write ``submaps`` under ``key`` into ``cache_dir`` (each file under a temporary name, then
    renamed: the npz first, the JSON that points to it last); ``summary`` goes into the JSON.
    Returns False, with a logged warning, when the folder cannot be written (the description is
    then not cached)."""
    sizes = [len(submap.features.keypoints) for submap in submaps]
    arrays = {
        "poses": np.array([submap.pose for submap in submaps]).reshape(-1, 4, 4),
        "radii": np.array([submap.radius for submap in submaps], dtype=np.float64),
        "stamps_ns": np.array([NO_STAMP if s.stamp_ns is None else s.stamp_ns for s in submaps], dtype=np.int64),
        "num_points": np.array([submap.num_points for submap in submaps], dtype=np.int64),
        "offsets": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        "keypoints": np.concatenate([s.features.keypoints for s in submaps]).astype(np.float64),
        "descriptors": np.concatenate([s.features.descriptors for s in submaps]).astype(np.float32),
        "seconds": np.array([sum(s.features.timings.values()) for s in submaps], dtype=np.float64),
        "key_sha256": np.array(_digest(key)),
    }
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        _replace(cache_dir / CACHE_NPZ, lambda handle: np.savez(handle, **arrays))
        text = json.dumps({"key": key, **summary}, indent=2) + "\n"
        _replace(cache_dir / CACHE_JSON, lambda handle: handle.write(text.encode()))
    except OSError as error:
        logger.warning("the submap description could not be cached in %s (%s)", cache_dir, error.strerror or error)
        return False
    return True


def _replace(path: Path, write) -> None:
    """Write ``path`` through ``write(handle)`` under a temporary name, then rename it into place."""
    partial = path.with_name(f".{path.name}.partial")
    try:
        with partial.open("wb") as handle:
            write(handle)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)

