"""Synthetic terrain scenes with a known motion for the registration tests (FPFH at 8 cm voxels, no network weights)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.config import RegistrationConfig
from dbenet_core.features import compute_features
from dbenet_core.geometry import invert_transform, make_transform, transform_points
from dbenet_core.presets import indoor, with_voxel_size


VOXEL = 0.08


def fpfh_config(**sections) -> RegistrationConfig:
    """Indoor preset at 8 cm voxels with the FPFH descriptor (no network weights needed), normals
    facing the frame origin: the terrain's clouds are in their sensor's frame."""
    config = with_voxel_size(indoor(), VOXEL)
    return config.replace(descriptor=dataclasses.replace(config.descriptor, name="fpfh", viewpoint="origin"), **sections)


def synthetic_terrain(layout_seed: int = 0, sample_seed: int = 1, count: int = 10000) -> np.ndarray:
    """A 4 x 4 m height field of 25 Gaussian bumps sampled at ``count`` random points: the same
    layout seed gives the same surface, the sample seed different points on it. Metres, own frame."""
    layout = np.random.default_rng(layout_seed)
    centres, widths, heights = layout.uniform(0, 4, (25, 2)), layout.uniform(0.15, 0.5, 25), layout.uniform(-0.4, 0.6, 25)
    xy = np.random.default_rng(sample_seed).uniform(0, 4, (count, 2))
    squared_distances = ((xy[:, None, :] - centres[None]) ** 2).sum(axis=-1)
    z = (heights * np.exp(-squared_distances / (2 * widths**2))).sum(axis=1)
    return np.column_stack([xy, z]).astype(np.float32)


KNOWN_MOTION = make_transform(Rotation.from_euler("zyx", [25.0, 5.0, -4.0], degrees=True).as_matrix(), [0.4, -0.2, 0.1])


@pytest.fixture(scope="module")
def terrain_pair() -> tuple[np.ndarray, np.ndarray]:
    """(source, target) clouds of the terrain: target in the terrain frame, source in a frame moved by
    KNOWN_MOTION (T_target_source) with 2 mm noise and independent sampling."""
    target = synthetic_terrain(sample_seed=1)
    source = synthetic_terrain(sample_seed=3)
    source = transform_points(source + np.random.default_rng(2).normal(scale=0.002, size=source.shape), invert_transform(KNOWN_MOTION))
    return source.astype(np.float32), target


@pytest.fixture(scope="module")
def terrain_features(terrain_pair):
    """FPFH features of the terrain pair, computed once for the tests that vary only the estimation."""
    return tuple(compute_features(points, fpfh_config()) for points in terrain_pair)
