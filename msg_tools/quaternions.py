"""Quaternions as ROS messages carry them: (x, y, z, w), unit norm, sign chosen so that w >= 0."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[4]`` (x, y, z, w; sign chosen so that w >= 0) of a 3x3 rotation matrix."""
    quaternion = Rotation.from_matrix(rotation).as_quat()
    if quaternion[3] < 0:
        quaternion = -quaternion
    return quaternion / np.linalg.norm(quaternion)
