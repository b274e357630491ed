"""Descriptor registry: ``dbenet`` (the network, fused with FPFH by the model's weight) and ``fpfh``
(Open3D FPFH, :mod:`dbenet_core.fpfh`), behind one interface.

A descriptor maps ``[N, 3]`` points (metres), a :class:`~dbenet_core.config.RegistrationConfig`
and the sensor's position in the points' frame (``viewpoint``, where normals face) to
``(keypoints [M, 3] float32, descriptors [M, D] float32)``, one descriptor per keypoint, keypoints
in the same frame as the input points.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Callable

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.errors import InputError
from dbenet_core.fpfh import fpfh_at, fuse_descriptors, invariant_part
from dbenet_core.pointcloud import voxel_downsample

Descriptor = Callable[[np.ndarray, RegistrationConfig, np.ndarray], tuple[np.ndarray, np.ndarray]]

DESCRIPTORS: dict[str, Descriptor] = {}


class DescriptorError(InputError):
    """A descriptor that is unknown or cannot run here (e.g. the network stack fails to import)."""


def register_descriptor(name: str) -> Callable[[Descriptor], Descriptor]:
    """Decorator adding a descriptor function to :data:`DESCRIPTORS` under ``name``."""

    def add(function: Descriptor) -> Descriptor:
        DESCRIPTORS[name] = function
        return function

    return add


def describe(points: np.ndarray, config: RegistrationConfig, viewpoint: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints and descriptors of ``points`` with the descriptor named by ``config.descriptor.name``;
    ``viewpoint`` is the sensor's position in the points' frame (default: its origin)."""
    name = config.descriptor.name
    try:
        descriptor = DESCRIPTORS[name]
    except KeyError:
        raise DescriptorError(f"unknown descriptor {name!r}; expected one of {sorted(DESCRIPTORS)}") from None
    keypoints, descriptors = descriptor(points, config, np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64))
    return np.ascontiguousarray(keypoints, dtype=np.float32), np.ascontiguousarray(descriptors, dtype=np.float32)


@register_descriptor("fpfh")
def fpfh_features(points: np.ndarray, config: RegistrationConfig, viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """33-d FPFH on the voxel-downsampled cloud, normals facing ``viewpoint``."""
    cloud = voxel_downsample(points, config.voxel_size)
    return np.asarray(cloud.points), fpfh_at(cloud, config, viewpoint)


@register_descriptor("dbenet")
def dbenet_features(points: np.ndarray, config: RegistrationConfig, viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """DBENet descriptors, one per voxel (keypoint: the voxel's centroid), from the model named (or
    checkpoint path) in the config: the network's 32-d unit descriptors, fused with FPFH at the same
    keypoints (normals facing ``viewpoint``; 65-d, or 64-d through the model's FPFH head:
    :func:`~dbenet_core.fpfh.invariant_part`) when the FPFH weight (the config's, else the model's) is above 0."""
    try:
        from dbenet_core.model.inference import extract_features
    except ImportError as error:
        raise DescriptorError(f"descriptor 'dbenet' is unavailable: the network does not import ({error})") from error
    model = descriptor_model(config)
    check_model_voxel(model.config.voxel_size, config)
    keypoints, network = extract_features(model, np.asarray(points, dtype=np.float32), voxel_size=config.voxel_size,
                                          keypoints="centroid")
    weight = config.descriptor.fpfh_weight
    weight = model.config.fpfh_weight if weight is None else weight
    if weight == 0.0:
        return keypoints, network
    return keypoints, fuse_descriptors(network, invariant_part(model, keypoints, config, viewpoint), weight)


def check_model_voxel(model_voxel: float, config: RegistrationConfig) -> None:
    """Refuse (DescriptorError) describing at ``config``'s voxel with a model trained at
    ``model_voxel`` (metres) unless ``config.descriptor.rescale``: the cloud would be scaled and
    the network would see the geometry at another size."""
    if config.descriptor.rescale or math.isclose(model_voxel, config.voxel_size, rel_tol=1e-6):
        return
    raise DescriptorError(
        f"the model {config.descriptor.model!r} was trained at {model_voxel:g} m voxels but the voxel size is "
        f"{config.voxel_size:g} m; use {model_voxel:g} m, or set descriptor.rescale to describe "
        f"the cloud scaled by {model_voxel / config.voxel_size:.3g}")


def descriptor_model(config: RegistrationConfig):
    """The network of ``config.descriptor`` (model name or checkpoint path, device), loaded once per process."""
    return cached_model(config.descriptor.model, config.descriptor.device)


def set_torch_threads(threads: int | None) -> None:
    """Set torch's intra-op thread count (process-wide) when ``threads`` (>= 1, validated by
    :class:`~dbenet_core.config.DescriptorConfig`) is given and differs; None leaves it.

    Call it once where the process starts, before starting threads that use torch: a thread takes
    the setting at its first torch call and keeps it (a later change reaches only the caller)."""
    import torch

    if threads is not None and threads != torch.get_num_threads():
        torch.set_num_threads(threads)


@lru_cache(maxsize=4)
def cached_model(name_or_path: str, device: str = "cpu"):
    """The network loaded once per ``(name or checkpoint path, device)``; evaluation mode."""
    try:
        from dbenet_core.checkpoints import load_model
    except ImportError as error:
        raise DescriptorError(f"descriptor 'dbenet' is unavailable: checkpoints do not import ({error})") from error
    return load_model(name_or_path, device=device)
