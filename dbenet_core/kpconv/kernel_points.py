"""KPConv kernel point dispositions from a repulsion optimisation (rigid kernels).

The "center" disposition of KPConv: one kernel point fixed at the origin, the others pushed apart
by a 1/r repulsion while a quadratic potential pulls them towards the centre; after convergence
the disposition is rescaled so that the mean distance of the free points to the centre is
``ratio`` (0.66) times the convolution radius. The 15-point disposition the network uses is
stored below (:data:`KERNEL_POINTS_15_CENTER`, unit radius) so that no optimisation runs at
import time; :func:`optimize_kernel_points` recomputes it from its seed.
"""

from __future__ import annotations

import numpy as np

CENTER_ATTRACTION = 10.0
MEAN_RADIUS_RATIO = 0.66


def optimize_kernel_points(
    num_points: int = 15,
    *,
    seed: int = 0,
    iterations: int = 4000,
    step: float = 1e-2,
    step_decay: float = 0.999,
    ratio: float = MEAN_RADIUS_RATIO,
) -> np.ndarray:
    """Kernel points [num_points, 3] for a unit convolution radius, the first one at the origin.

    Gradient descent on E = sum_{i<j} 1 / |x_i - x_j| + (CENTER_ATTRACTION / 2) sum_i |x_i|^2 over
    the free points (the centre point repels them but does not move); each move is clipped to 5 %
    of the radius. Deterministic for a given ``seed``.
    """
    if num_points < 2:
        raise ValueError(f"num_points must be at least 2, got {num_points}")
    rng = np.random.default_rng(seed)
    free = rng.uniform(-1.0, 1.0, size=(num_points - 1, 3))
    free *= 0.5 / np.linalg.norm(free, axis=1, keepdims=True).max()
    clip = 0.05
    for _ in range(iterations):
        points = np.concatenate([np.zeros((1, 3)), free])
        differences = free[:, None, :] - points[None, :, :]
        distances = np.sqrt((differences**2).sum(axis=-1))
        distances[np.arange(num_points - 1), np.arange(1, num_points)] = np.inf
        repulsion = -(differences / distances[..., None] ** 3).sum(axis=1)
        gradients = repulsion + CENTER_ATTRACTION * free
        norms = np.linalg.norm(gradients, axis=1, keepdims=True)
        moves = np.minimum(step * norms, clip)
        free = free - moves * gradients / np.maximum(norms, 1e-12)
        step *= step_decay
    free *= ratio / np.linalg.norm(free, axis=1).mean()
    return np.concatenate([np.zeros((1, 3)), free])


# optimize_kernel_points(15, seed=0), rounded to 12 decimals (unit convolution radius).
KERNEL_POINTS_15_CENTER = np.array(
    [
        [0.000000000000, 0.000000000000, 0.000000000000],
        [-0.075597970866, -0.652057206245, -0.077800928547],
        [-0.524645217957, 0.144644584091, 0.375170114608],
        [0.362670644797, 0.550219222091, 0.051536955898],
        [0.085681116036, 0.353641798022, -0.543356997873],
        [0.445442519929, -0.471544209937, 0.127099317398],
        [-0.220424440608, 0.623129758229, 0.007043985917],
        [-0.283468799886, -0.223319035738, -0.553806187751],
        [-0.561165194956, -0.345675961074, 0.050288907706],
        [-0.085681108126, -0.353641734564, 0.543357040422],
        [0.481964029419, 0.018776940912, 0.451979401527],
        [0.299626559524, -0.296230495712, -0.509311956949],
        [0.622893278096, 0.088083734674, -0.202957698896],
        [-0.002460968229, 0.329874960663, 0.572820245788],
        [-0.544834446983, 0.234097646101, -0.292062198235],
    ]
)


def kernel_points(radius: float) -> np.ndarray:
    """The stored 15-point "center" disposition scaled to ``radius`` metres, float32 [15, 3]."""
    if not radius > 0:
        raise ValueError(f"kernel radius must be positive, got {radius}")
    return (KERNEL_POINTS_15_CENTER * radius).astype(np.float32)
