"""The real pairs that the shipped DBENet weights are tested on, and how they are measured.

Used by test/test_shipped_weights.py (floors and ceilings) and scripts/measure_shipped_weights.py
(prints the current figures). Each pair is registered with its preset, the shipped model of that
preset (or the checkpoint in ``$DBENET_TEST_MODEL_<PRESET>``, e.g. an untrained one), RANSAC only
(no ICP: refinement rescues a bad descriptor from the identity on consecutive scans) and the
preset's seeds. Figures: ``inlier_ratio`` = fraction of the correspondences RANSAC received whose
source point, mapped by the ground truth, lies within ``MATCH_INLIER_DISTANCE`` of its target point
(10 cm indoors, 1.2 m = 4 voxels outdoors, as in dbenet_core.training.model_report); rotation
error (deg) and translation error (m) of the RANSAC estimate against the ground truth.

Hilti keyframes: only frames 20-29 of ../shared/data/train/hilti_os0; frames 0-19 are a training split.
"""

from __future__ import annotations

import os
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbenet_core.config import RefineConfig, RegistrationConfig
from dbenet_core.evaluation.metrics import MATCH_INLIER_DISTANCE, inlier_ratio
from dbenet_core.features import Features, compute_features
from dbenet_core.geometry import invert_transform, transform_errors, transform_points
from dbenet_core.io import read_points, read_transform
from dbenet_core.presets import preset
from dbenet_core.registration import register_features

HILTI = "train/hilti_os0"
HILTI_TEST_FRAMES = range(20, 30)


@dataclass(frozen=True)
class RealPair:
    """A pair of shared clouds (paths relative to ../shared/data) with ``truth`` = T_target_source."""

    name: str
    preset: str
    source: str
    target: str
    truth: str | tuple[int, int]  # a transform file, or (source frame, target frame) of the Hilti poses


PAIRS = [
    RealPair("geotransformer_demo", "indoor", "3dmatch/geotransformer_demo/src.npy",
             "3dmatch/geotransformer_demo/ref.npy", "3dmatch/geotransformer_demo/gt.npy"),
    RealPair("redkitchen_5_to_0", "indoor", "3dmatch/redkitchen_0_5/cloud_bin_5.npy",
             "3dmatch/redkitchen_0_5/cloud_bin_0.npy", "3dmatch/redkitchen_0_5/gt_T_5_to_0.txt"),
    RealPair("kitti_1_to_0", "outdoor", "kitti/seq00_000000_000001/000001.bin",
             "kitti/seq00_000000_000001/000000.bin", "kitti/seq00_000000_000001/T_velo1_to_velo0_icp.txt"),
    *[RealPair(f"hilti_{source}_to_{target}", "outdoor", f"{HILTI}/velodyne/{source:06d}.bin",
               f"{HILTI}/velodyne/{target:06d}.bin", (source, target))
      for source, target in ((21, 20), (25, 24), (29, 28))],
]
assert all(int(Path(pair.source).stem) in HILTI_TEST_FRAMES and int(Path(pair.target).stem) in HILTI_TEST_FRAMES
           for pair in PAIRS if pair.source.startswith(HILTI))


@dataclass
class PairFigures:
    """What one pair measured: IR of RANSAC's correspondences, errors (deg, m), RANSAC inliers."""

    name: str
    model: str
    inlier_ratio: float
    rotation_error_deg: float
    translation_error_m: float
    num_inliers: int
    accepted: bool


def model_of(preset_name: str) -> str:
    """The model under test for a preset: ``$DBENET_TEST_MODEL_<PRESET>`` (a checkpoint path) or the shipped one."""
    return os.environ.get(f"DBENET_TEST_MODEL_{preset_name.upper()}", preset_name)


def ransac_config(preset_name: str, fused: bool = False) -> RegistrationConfig:
    """The preset with the model under test and no ICP refinement: its network alone (FPFH weight 0),
    or, with ``fused``, its descriptor as registration uses it (the model's own FPFH weight)."""
    config = preset(preset_name)
    descriptor = dataclasses.replace(config.descriptor, name="dbenet", model=model_of(preset_name),
                                     fpfh_weight=None if fused else 0.0)
    return config.replace(descriptor=descriptor, refine=RefineConfig(method="none"))


def hilti_truth(root: Path, source: int, target: int) -> np.ndarray:
    """T_target_source between two Hilti keyframes from poses.txt (T_frame0_sensor per line)."""
    poses = np.loadtxt(root / HILTI / "poses.txt").reshape(-1, 3, 4)
    pose = {index: np.vstack([poses[index], [0.0, 0.0, 0.0, 1.0]]) for index in (source, target)}
    return invert_transform(pose[target]) @ pose[source]


def truth_of(pair: RealPair, root: Path) -> np.ndarray:
    """The pair's ground truth T_target_source (4x4, metres)."""
    if isinstance(pair.truth, tuple):
        return hilti_truth(root, *pair.truth)
    return read_transform(root / pair.truth)


class FeatureCache:
    """Features of each shared cloud under each preset (network alone or fused), computed once."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._features: dict[tuple[str, str, bool], Features] = {}

    def features(self, path: str, preset_name: str, fused: bool = False) -> Features:
        key = (path, preset_name, fused)
        if key not in self._features:
            points = read_points(self.root / path)[:, :3]
            self._features[key] = compute_features(points, ransac_config(preset_name, fused), Path(path).name)
        return self._features[key]


def measure(pair: RealPair, cache: FeatureCache, fused: bool = False, T_moved: np.ndarray | None = None) -> PairFigures:
    """Register ``pair`` (RANSAC only) with the model under test (its network alone, or with
    ``fused`` its descriptor as shipped) and return its figures; ``T_moved`` (4 x 4) re-poses the
    source first (its features are then computed afresh)."""
    config = ransac_config(pair.preset, fused)
    truth = truth_of(pair, cache.root)
    source = cache.features(pair.source, pair.preset, fused)
    if T_moved is not None:
        moved = transform_points(read_points(cache.root / pair.source)[:, :3], T_moved)
        source, truth = compute_features(moved, config, "moved source"), truth @ invert_transform(T_moved)
    result = register_features(source, cache.features(pair.target, pair.preset, fused), config)
    rotation_error, translation_error = transform_errors(result.transformation, truth)
    ratio = inlier_ratio(*result.matched_points(), truth, MATCH_INLIER_DISTANCE[pair.preset])
    return PairFigures(pair.name, config.descriptor.model, ratio, rotation_error, translation_error,
                       result.num_inliers, result.accepted)
