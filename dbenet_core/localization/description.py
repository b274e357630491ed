"""Describe a prior map's submaps once: from the cache beside the map when its key still holds,
else computed (:mod:`.submaps`) and cached (:mod:`.submap_cache`) for the next start."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from dbenet_core.config import RegistrationConfig
from dbenet_core.features import RegistrationError
from dbenet_core.localization.errors import MapError
from dbenet_core.localization.map_files import PriorMap
from dbenet_core.localization.submap_cache import CACHE_NPZ, cache_key, load_submaps, save_submaps
from dbenet_core.localization.submaps import Submap, SubmapLayout, describe_submap, submap_keyframes

logger = logging.getLogger(__name__)


@dataclass
class DescribedMap:
    """The described submaps of a map (their ``index`` is their place in ``submaps``), whether they
    came from the cache (``cache_hit``), the cache file (``cache_path``; ``cached``: whether it holds
    them now), the wall ``seconds`` this call took, and on a miss the keyframes ``skipped`` (why:
    too few points or keypoints around them; the cache's JSON keeps the list)."""

    submaps: list[Submap]
    cache_hit: bool
    cache_path: Path
    cached: bool
    seconds: float
    skipped: list[str] = field(default_factory=list)


def describe_submaps(prior_map: PriorMap, config: RegistrationConfig, cache_dir: Path | str | None = None,
                     layout: SubmapLayout = SubmapLayout(), progress: bool = False) -> DescribedMap:
    """The submaps of ``prior_map`` (``layout``) described with ``config`` (its descriptor, model,
    voxel and range), read from ``cache_dir`` (default: the map's folder) when cached under the
    same key, else computed and cached there. MapError when no submap can be described; a cache
    that cannot be written is logged and the description returned all the same."""
    started = time.perf_counter()
    cache_dir = prior_map.path.parent if cache_dir is None else Path(cache_dir)
    key = cache_key(prior_map, config, layout)
    cached = load_submaps(cache_dir, key)
    if cached is not None:
        return DescribedMap(cached, True, cache_dir / CACHE_NPZ, True, time.perf_counter() - started)
    poses, stamps = submap_keyframes(prior_map, layout)
    submaps, skipped = [], []
    for pose, stamp in tqdm(list(zip(poses, stamps)), desc="submaps", unit="submap", disable=not progress):
        try:
            submaps.append(describe_submap(prior_map, len(submaps), pose, stamp, layout.radius, config))
        except RegistrationError as error:
            skipped.append(f"keyframe at {pose[:3, 3].round(2).tolist()}: {error}")
            logger.warning("submap left out: %s", skipped[-1])
    if not submaps:
        raise MapError(f"{prior_map.path}: none of the {len(poses)} submaps could be described ({'; '.join(skipped[:3])})")
    seconds = time.perf_counter() - started
    summary = {"submaps": len(submaps), "keypoints": sum(len(s.features.keypoints) for s in submaps),
               "describe_seconds": seconds, "skipped": skipped}
    written = save_submaps(cache_dir, key, submaps, summary)
    return DescribedMap(submaps, False, cache_dir / CACHE_NPZ, written, seconds, skipped)
