"""Descriptor extraction with a DBENet / FCGF network: one 32-d unit descriptor per voxel."""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from dbenet_core.model.dbenet import FCGF, ModelInputError, check_cloud, prepare_batch


def model_device(model: torch.nn.Module) -> torch.device:
    """The device holding the model's parameters."""
    return next(model.parameters()).device


def extract_features(model: FCGF, points: np.ndarray, voxel_size: float | None = None,
                     keypoints: Literal["first", "centroid"] = "first") -> tuple[np.ndarray, np.ndarray]:
    """Keypoints [M, 3] float32 (metres, the cloud's frame) and their descriptors [M, 32] float32.

    ``points`` [N, 3] metres. One keypoint per voxel: its first input point (the point the network
    saw, FCGF's convention) or, with ``keypoints="centroid"``, the mean of its input points (less
    noisy: the registration's choice, docs/MODELS.md). ``voxel_size``
    (metres) defaults to the model's; another value runs the network on the cloud scaled by
    model voxel / ``voxel_size``, which is the same network at that voxel size (every length in
    the architecture is a multiple of the voxel), and returns keypoints in the original units.
    Runs in eval mode without gradients on the model's device; the model's mode is restored.
    """
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ModelInputError(f"voxel_size must be a positive number of metres, got {voxel_size}")
    scale = 1.0 if voxel_size is None else model.config.voxel_size / float(voxel_size)
    cloud = check_cloud(points, "points") * scale
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            batch = prepare_batch([cloud], model.config)
            features = model(batch.to(model_device(model))).features
    finally:
        model.train(was_training)
    if keypoints == "centroid":
        located = batch.centroids / scale
    else:
        located = np.asarray(points)[batch.source_indices.numpy()]
    return located.astype(np.float32), features.cpu().numpy().astype(np.float32)
