"""visualization_msgs/MarkerArray of feature correspondences as two LINE_LIST markers.

Marker id 0 draws inlier correspondences (green), id 1 a random sample of outliers (red). At most
``max_markers`` lines are drawn in all: outliers get up to half of that budget, inliers the rest
(and outliers take what inliers leave). An empty group is sent as a DELETE of its marker so that
a stale drawing disappears at once.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from msg_tools.messages import Flavour, MessageError, make_duration, make_header, make_message

INLIER_COLOUR = (0.1, 0.9, 0.1, 1.0)
OUTLIER_COLOUR = (0.9, 0.1, 0.1, 0.6)
INLIER_MARKER_ID = 0
OUTLIER_MARKER_ID = 1
LINE_LIST = 5
ADD = 0
DELETE = 2


def _sample(indices: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    if indices.size <= count:
        return indices
    return np.sort(rng.choice(indices, size=count, replace=False))


def _line_marker(
    marker_id: int,
    colour: tuple[float, float, float, float],
    segments: np.ndarray,
    header: Any,
    namespace: str,
    lifetime: Any,
    line_width: float,
    flavour: Flavour,
) -> Any:
    points = [
        make_message(flavour, "geometry_msgs/msg/Point", x=float(x), y=float(y), z=float(z))
        for x, y, z in segments.reshape(-1, 3)
    ]
    r, g, b, a = colour
    return make_message(
        flavour,
        "visualization_msgs/msg/Marker",
        header=header,
        ns=namespace,
        id=marker_id,
        type=LINE_LIST,
        action=ADD if points else DELETE,
        pose=make_message(
            flavour, "geometry_msgs/msg/Pose", orientation=make_message(flavour, "geometry_msgs/msg/Quaternion", w=1.0)
        ),
        scale=make_message(flavour, "geometry_msgs/msg/Vector3", x=float(line_width)),
        color=make_message(flavour, "std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a),
        lifetime=lifetime,
        points=points,
    )


def correspondence_markers(
    source_points: np.ndarray,
    target_points: np.ndarray,
    inlier_mask: np.ndarray,
    *,
    stamp_ns: int,
    frame_id: str,
    namespace: str = "correspondences",
    lifetime_s: float = 1.0,
    max_markers: int = 500,
    seed: int = 0,
    line_width: float = 0.02,
    flavour: Flavour = "rclpy",
) -> Any:
    """MarkerArray of lines source_points[k] -> target_points[k] ([K,3] metres, both in ``frame_id``).

    ``inlier_mask`` [K] bool selects the green lines; at most ``max_markers`` lines are drawn,
    sampled reproducibly with ``seed``; ``line_width`` in metres; markers expire after ``lifetime_s``.
    """
    source = np.asarray(source_points, dtype=np.float64)
    target = np.asarray(target_points, dtype=np.float64)
    mask = np.asarray(inlier_mask)
    if source.ndim != 2 or source.shape[1] != 3 or source.shape != target.shape:
        raise MessageError(f"source and target points must both be [K, 3], have {source.shape} and {target.shape}")
    if mask.dtype != np.bool_ or mask.shape != (source.shape[0],):
        raise MessageError(
            f"inlier_mask must be a bool array of shape ({source.shape[0]},), is {mask.dtype} {mask.shape}"
        )
    if max_markers < 0:
        raise MessageError(f"max_markers must be non-negative, got {max_markers}")
    if not (np.isfinite(source).all() and np.isfinite(target).all()):
        raise MessageError("correspondence points contain NaN or Inf")
    rng = np.random.default_rng(seed)
    inliers, outliers = np.flatnonzero(mask), np.flatnonzero(~mask)
    num_inliers = min(inliers.size, max_markers - min(outliers.size, max_markers // 2))
    num_outliers = min(outliers.size, max_markers - num_inliers)
    header = make_header(stamp_ns, frame_id, flavour)
    lifetime = make_duration(lifetime_s, flavour)
    segments = np.stack([source, target], axis=1)
    markers = [
        _line_marker(
            marker_id, colour, segments[_sample(indices, count, rng)], header, namespace, lifetime, line_width, flavour
        )
        for marker_id, colour, indices, count in (
            (INLIER_MARKER_ID, INLIER_COLOUR, inliers, num_inliers),
            (OUTLIER_MARKER_ID, OUTLIER_COLOUR, outliers, num_outliers),
        )
    ]
    return make_message(flavour, "visualization_msgs/msg/MarkerArray", markers=markers)
