"""Degeneracy per direction (the degeneracy factor of Zhang et al., ICRA 2016; X-ICP, Tuna et al.,
T-RO 2023): the eigen-directions of a registration's 6x6 information that the geometry does not
constrain, the solution remapped so that it moves only along the constrained ones, and the
point-to-plane information of a set of matched points.

Information matrices are over (x, y, z, roll, pitch, yaw) of a perturbation on the right of a pose
(in the moving cloud's own frame). Translation and rotation are judged as two blocks, each as the
share of the information that the points would give if every one of them constrained that motion:
a translation direction against the block's strongest, a rotation axis against the points'
"inertia" about it (sum of |a x p|^2, a rotation moves a far point more), so both shares are
dimensionless and a rotation is not judged weak for having a short lever. A leaf: plain arrays in,
plain arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.spatial.transform import Rotation

from dbenet_core.geometry import make_transform


@dataclass
class Degeneracy:
    """Unit directions ``[k, 3]`` (the cloud's frame) along which translation / rotation is not
    constrained, and the projections ``[3, 3]`` onto the constrained complement of each block."""

    translation: np.ndarray
    rotation: np.ndarray
    keep_translation: np.ndarray
    keep_rotation: np.ndarray

    @property
    def any(self) -> bool:
        return len(self.translation) > 0 or len(self.rotation) > 0

    def describe(self) -> str:
        """One line naming the unconstrained directions, e.g. ``translation along (1.00, 0.02, 0.00)``."""
        parts = [f"{name} along ({', '.join(f'{c:.2f}' for c in _canonical(v))})"
                 for name, vectors in (("translation", self.translation), ("rotation", self.rotation)) for v in vectors]
        return "; ".join(parts) or "none"


def _canonical(vector: np.ndarray) -> np.ndarray:
    """The sign of a direction that makes its largest component positive (an axis has no sign)."""
    return vector if vector[np.argmax(np.abs(vector))] >= 0 else -vector


def _weak(values: np.ndarray, vectors: np.ndarray, min_share: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (rows) whose share is below ``min_share``, and the projection onto the others."""
    weak = values < min_share
    strong = vectors[:, ~weak] / np.linalg.norm(vectors[:, ~weak], axis=0, keepdims=True)
    keep = strong @ np.linalg.pinv(strong) if strong.size else np.zeros((3, 3))
    directions = vectors[:, weak] / np.linalg.norm(vectors[:, weak], axis=0, keepdims=True)
    return directions.T.copy(), keep


def information_shares(information: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Shares (ascending) and directions (columns) of the translation and rotation blocks of a 6x6
    ``information`` of residuals at ``[N, 3]`` ``points`` (the cloud's frame, metres)."""
    translation_block = (information[:3, :3] + information[:3, :3].T) / 2.0
    rotation_block = (information[3:, 3:] + information[3:, 3:].T) / 2.0
    values, vectors = np.linalg.eigh(translation_block)
    per_point = max(values[-1], 0.0) / max(len(points), 1)
    if per_point <= 0.0:
        return np.zeros(3), np.eye(3), np.zeros(3), np.eye(3)
    centred = np.asarray(points, dtype=np.float64)
    inertia = per_point * (np.sum(centred**2) * np.eye(3) - centred.T @ centred)
    inertia += 1e-9 * max(np.trace(inertia), 1e-300) * np.eye(3)
    rotation_values, rotation_vectors = scipy.linalg.eigh(rotation_block, inertia)
    return values / values[-1], vectors, rotation_values, rotation_vectors


def find_degeneracy(information: np.ndarray, points: np.ndarray, min_share: float) -> Degeneracy:
    """Directions whose share of the information (module docstring) is below ``min_share``; a
    non-finite information constrains nothing."""
    if not np.isfinite(information).all():
        return Degeneracy(np.eye(3), np.eye(3), np.zeros((3, 3)), np.zeros((3, 3)))
    translation_values, translation_vectors, rotation_values, rotation_vectors = information_shares(information, points)
    translation, keep_translation = _weak(translation_values, translation_vectors, min_share)
    rotation, keep_rotation = _weak(rotation_values, rotation_vectors, min_share)
    return Degeneracy(translation, rotation, keep_translation, keep_rotation)


def remap(start: np.ndarray, estimate: np.ndarray, degeneracy: Degeneracy) -> np.ndarray:
    """``estimate`` (4x4) moved back to ``start`` along the unconstrained directions: the motion
    ``start^-1 estimate``, split into translation and rotation vector in ``start``'s frame, keeps
    only its constrained components (solution remapping)."""
    delta = np.linalg.inv(start) @ estimate
    translation = degeneracy.keep_translation @ delta[:3, 3]
    rotation = degeneracy.keep_rotation @ Rotation.from_matrix(delta[:3, :3]).as_rotvec()
    return start @ make_transform(Rotation.from_rotvec(rotation).as_matrix(), translation)


def point_to_plane_information(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """6x6 information (x, y, z, roll, pitch, yaw; the points' frame) of point-to-plane residuals
    at ``[N, 3]`` points with unit ``normals``: the sum of J^T J, J = [n, p x n]."""
    jacobians = np.hstack([normals, np.cross(points, normals)])
    return jacobians.T @ jacobians
