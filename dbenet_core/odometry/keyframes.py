"""The keyframes that the learned registration can use: a pose, learned features and a stamp."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.features import Features

# Keyframes with learned features kept for recovery (the newest first) and the next check.
GLOBAL_KEYFRAMES = 3


@dataclass
class GlobalKeyframe:
    """A keyframe for the learned registration: ``pose`` T_s0_sk, its ``features``, ``stamp`` (s)."""

    pose: np.ndarray
    features: Features
    stamp: float | None
