"""The descriptors a training loss and its validation see: the network's, or, for a model with an
FPFH weight, the fused descriptor that registration computes (:func:`dbenet_core.descriptors.dbenet_features`).

Training through the fusion (``dbenet train --fused-loss``) is meant to make the network learn what
FPFH misses instead of re-learning it: the FPFH columns are constants (no gradient), the network's
columns carry the gradient. On the real-data yardstick it has so far done worse than training the
network alone and fusing afterwards (docs/MODELS.md), so it is off by default.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import torch

from dbenet_core.config import RegistrationConfig
from dbenet_core.fpfh import fpfh_at, fpfh_part, network_scale
from dbenet_core.model.config import ModelConfig
from dbenet_core.pointcloud import to_open3d
from dbenet_core.presets import preset, with_voxel_size


def fpfh_settings(preset_name: str, model_config: ModelConfig) -> RegistrationConfig:
    """The preset's FPFH radii at the model's voxel size (the settings registration uses)."""
    return with_voxel_size(preset(preset_name), model_config.voxel_size)


def training_descriptors(output, batch, viewpoints: Sequence[np.ndarray], model_config: ModelConfig,
                         settings: RegistrationConfig):
    """``output`` (the :class:`~dbenet_core.model.dbenet.ModelOutput` of ``batch``, a
    :class:`~dbenet_core.model.dbenet.ModelInput`) with its features replaced by the fused descriptors
    when ``model_config.fpfh_weight`` > 0, FPFH at the voxel centroids as in registration (cloud ``b``
    of the batch has its sensor at ``viewpoints[b]``, metres in its frame); unchanged otherwise."""
    weight = model_config.fpfh_weight
    if weight == 0.0:
        return output
    features = output.features
    fpfh = torch.zeros((len(features), 33), dtype=features.dtype, device=features.device)
    for cloud, viewpoint in enumerate(viewpoints):
        rows = output.batch == cloud
        centroids = batch.centroids[rows.cpu().numpy()].astype(np.float32)  # registration's keypoints are float32
        part = fpfh_part(fpfh_at(to_open3d(centroids), settings, np.asarray(viewpoint, dtype=np.float64)), weight)
        fpfh[rows] = torch.from_numpy(part).to(features)
    return dataclasses.replace(output, features=torch.cat([fpfh, network_scale(weight) * features], dim=1))
