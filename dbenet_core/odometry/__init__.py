"""Sequential odometry: :class:`Odometry` (the coordinator of the stream rules) and its parts, one
module each: the step type (:mod:`.step`), the motion prior (:mod:`.motion`), the keyframes the
learned registration can use (:mod:`.keyframes`), the keyframe checks (:mod:`.checks`) and the
global recovery (:mod:`.recovery`). Tracking itself is :mod:`dbenet_core.tracking`."""

from dbenet_core.odometry.odometry import Odometry
from dbenet_core.odometry.step import Estimator, OdometryStep

__all__ = ["Estimator", "Odometry", "OdometryStep"]
