"""Validation during training: the feature-match recall of a model on held-out pairs."""

from __future__ import annotations

import numpy as np
import torch

from dbenet_core.datasets.training_pairs import PairDataset
from dbenet_core.evaluation.metrics import feature_match_recall, inlier_ratio
from dbenet_core.matching import match_features
from dbenet_core.model import prepare_batch
from dbenet_core.training.batch_loss import split_clouds
from dbenet_core.training.fused_descriptors import fpfh_settings, training_descriptors
from dbenet_core.training.train_config import PresetName


@torch.no_grad()
def evaluate_pairs(model: torch.nn.Module, dataset: PairDataset, count: int, inlier_distance: float,
                   device: str = "cpu", fused_preset: PresetName | None = None) -> dict:
    """Feature-match recall over the first ``count`` pairs (epoch-0 augmentation) of ``dataset``.

    Mutual nearest neighbours in feature space (the network's descriptors, or with ``fused_preset``
    the descriptor fused with FPFH at the model's weight and that preset's radii); a match is an
    inlier when the ground truth puts its two points within ``inlier_distance`` metres; a pair counts
    for FMR when > 5 % of its matches are inliers.
    """
    was_training = model.training
    model.eval()
    ratios = []
    for index in range(min(count, len(dataset))):
        pair = dataset.sample(index, 0)
        batch = prepare_batch([pair.points0, pair.points1], model.config)
        output = model(batch.to(device))
        if fused_preset is not None:
            output = training_descriptors(output, batch, [pair.viewpoint0, pair.viewpoint1], model.config,
                                          fpfh_settings(fused_preset, model.config))
        features0, points0 = (tensor.cpu().numpy() for tensor in split_clouds(output, 0))
        features1, points1 = (tensor.cpu().numpy() for tensor in split_clouds(output, 1))
        source, target = match_features(features0, features1, mutual=True)
        ratios.append(inlier_ratio(points0[source], points1[target], pair.T_1_0, inlier_distance))
    model.train(was_training)
    return {"fmr": feature_match_recall(ratios), "inlier_ratio": float(np.mean(ratios)), "pairs": len(ratios)}
