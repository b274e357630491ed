"""Shared pieces of bench/compare.py: the real pairs, one outcome per registration, success
criteria, the 30-degree guesses, a method's drive (:class:`DriveRun`) and the peers' availability."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from dbenet_core.evaluation.metrics import PAIR_MAX_ROTATION_DEG, PAIR_MAX_TRANSLATION, kitti_success
from dbenet_core.geometry import invert_transform, make_transform, transform_errors
from dbenet_core.presets import preset


ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KITTI = "kitti/seq00_000000_000001/"
OFFSET_DEG = 30.0
PEERS = {"small_gicp": "small-gicp", "kiss_icp": "kiss-icp"}
GICP_DISTANCE = {"indoor": 0.25, "outdoor": 1.0}


@dataclass(frozen=True)
class Pair:
    """A real pair: source / target / ground-truth ``T_target_source`` files under the data folder."""

    name: str
    source: str
    target: str
    truth: str
    preset: str


PAIRS = (
    Pair("3DMatch demo", "3dmatch/geotransformer_demo/src.npy", "3dmatch/geotransformer_demo/ref.npy",
         "3dmatch/geotransformer_demo/gt.npy", "indoor"),
    Pair("redkitchen 5->0", "3dmatch/redkitchen_0_5/cloud_bin_5.npy", "3dmatch/redkitchen_0_5/cloud_bin_0.npy",
         "3dmatch/redkitchen_0_5/gt_T_5_to_0.txt", "indoor"),
    Pair("KITTI 1->0", KITTI + "000001.bin", KITTI + "000000.bin", KITTI + "T_velo1_to_velo0_icp.txt", "outdoor"),
)


@dataclass
class Outcome:
    """One timed estimate of ``T_target_source``: wall seconds, the stages' seconds, errors
    (degrees, metres) against the ground truth and whether they meet the case's success criterion."""

    method: str
    case: str
    seconds: float
    rotation_error_deg: float
    translation_error: float
    success: bool
    accepted: bool | None = None
    stages: dict[str, float] = field(default_factory=dict)
    seed_successes: int | None = None
    seed_accepted: int | None = None
    seeds: int | None = None


def require_peer(module: str) -> Any:
    """Import a benchmark-only peer, or exit with the command that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise SystemExit(f"bench/compare.py needs the peer {module!r}: pip install {PEERS[module]} "
                         "(benchmark-only dependency)") from None


def peer_versions() -> dict[str, str]:
    """Versions of the packages whose speed is compared."""
    from importlib.metadata import version

    names = ("numpy", "torch", "open3d", "small_gicp", "kiss-icp")
    return {name: version(name) for name in names}


def is_success(protocol: str, transformation: np.ndarray, truth: np.ndarray) -> tuple[float, float, bool]:
    """``(rotation error deg, translation error m, success)``: indoor RE < PAIR_MAX_ROTATION_DEG
    and TE < PAIR_MAX_TRANSLATION (15 deg, 0.3 m); outdoor (KITTI, drive) RTE < 2 m and RRE < 5 deg."""
    rotation_error, translation_error = transform_errors(transformation, truth)
    if protocol == "indoor":
        success = rotation_error < PAIR_MAX_ROTATION_DEG and translation_error < PAIR_MAX_TRANSLATION
        return rotation_error, translation_error, success
    return rotation_error, translation_error, kitti_success(translation_error, rotation_error)


def outcome(method: str, case: str, protocol: str, transformation: np.ndarray, truth: np.ndarray, seconds: float,
            **extra: Any) -> Outcome:
    """An :class:`Outcome` scored against ``truth`` by the ``protocol``'s success criterion."""
    rotation_error, translation_error, success = is_success(protocol, transformation, truth)
    return Outcome(method, case, seconds, rotation_error, translation_error, success, **extra)


def rotation_about(centre: np.ndarray, axis: np.ndarray, degrees: float) -> np.ndarray:
    """4x4 rotation by ``degrees`` about ``axis`` through the point ``centre`` (metres)."""
    rotation = Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).as_matrix()
    return make_transform(rotation, centre - rotation @ centre)


def offset_guesses(protocol: str, source: np.ndarray, truth: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """Initial guesses for local methods: identity and the truth rotated 30 degrees about the source
    centroid, about z (both protocols) and about a seeded random axis (indoor)."""
    centre = source.mean(axis=0).astype(np.float64)
    guesses = {"identity": np.eye(4), "30 deg z": truth @ rotation_about(centre, np.array([0.0, 0.0, 1.0]), OFFSET_DEG)}
    if protocol == "indoor":
        axis = np.random.default_rng(seed).normal(size=3)
        guesses["30 deg random axis"] = truth @ rotation_about(centre, axis, OFFSET_DEG)
    return guesses


@dataclass
class DriveRun:
    """A method's drive: per-frame outcomes (frames 1..N-1, relative motion against its reference
    scan) and the estimated poses ``T_first_sensor`` [N, 4, 4] (None when it builds none)."""

    method: str
    frames: list[Outcome]
    poses: np.ndarray | None


def drive_truth(poses: np.ndarray) -> np.ndarray:
    """Ground-truth poses relative to the first scan, ``T_first_sensor`` [N, 4, 4]."""
    first = invert_transform(poses[0])
    return np.array([first @ pose for pose in poses])


def relative(poses: np.ndarray, reference: int, frame: int) -> np.ndarray:
    """``T_reference_frame`` from poses ``T_world_sensor``."""
    return invert_transform(poses[reference]) @ poses[frame]
