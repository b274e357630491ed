"""One scan tracked from the motion prior, judged by the jump gate, and confirmed from a second
seed when it departs from the prior by more than the gate.

A constant-velocity prior is a poor model of a hand or a legged robot: a turn of tens of degrees
between scans is motion, not a tracking failure. So a departure beyond the gate is not refused at
once: tracking runs again from a second seed (the last pose, i.e. at rest, or halfway to the
estimate when the robot was at rest already) and the estimate stands when both converge to the
same pose. When tracking from the prior fails its health checks, the prior with a wider reach and
then the last pose are tried, under the same rule.

Frames: poses T_odom_sensor; metres, degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.geometry import invert_transform, motion_magnitude, scale_motion, within
from dbenet_core.tracking import Tracker, TrackResult


@dataclass
class Tracked:
    """The estimate (its ``reason`` None when it stands) and a ``note`` for the diagnostics when it
    needed another seed."""

    result: TrackResult
    note: str | None = None


def _departure(pose: np.ndarray, reference: np.ndarray) -> str:
    rotation_deg, translation = motion_magnitude(invert_transform(reference) @ pose)
    return f"{translation:.2f} m / {rotation_deg:.1f} deg"


def track_scan(tracker: Tracker, prepared: np.ndarray, pose: np.ndarray, prior_pose: np.ndarray,
               gate: tuple[float, float], tolerance: tuple[float, float], poor_guess: bool) -> Tracked:
    """Track ``prepared`` points (sensor frame) from ``prior_pose``; ``pose`` is the last published
    pose; ``gate`` the largest unconfirmed departure from a seed (m, deg); two estimates agree
    within ``tolerance`` (m, deg); ``poor_guess``: the prior is far from certain (after a gap).

    The first estimate within the gate of its seed stands; else two estimates from different
    seeds that agree stand (confirmed); else tracking failed."""
    first = tracker.track(prepared, prior_pose, prior_pose, poor_guess)
    if first.reason is None and within(invert_transform(prior_pose) @ first.pose, gate):
        return Tracked(first)
    at_rest = within(invert_transform(pose) @ prior_pose, tolerance)
    seeds = [] if first.reason is None or poor_guess else [(prior_pose, "the prior with a wider reach")]
    if not at_rest and not poor_guess:  # after a gap, rest is no evidence: a self-similar place fits it too
        seeds.append((pose, "rest"))
    elif first.reason is None:
        seeds.append((pose @ scale_motion(invert_transform(pose) @ first.pose, 0.5), "halfway"))
    healthy = [first] if first.reason is None else []
    for seed_pose, name in seeds:
        retry = tracker.track(prepared, seed_pose, prior_pose, poor_guess=True)
        if retry.reason is not None:
            continue
        if name != "halfway" and within(invert_transform(seed_pose) @ retry.pose, gate):
            return Tracked(retry, f"tracking from the prior failed ({first.reason}); tracked from {name}")
        agreeing = [other for other in healthy if within(invert_transform(other.pose) @ retry.pose, tolerance)]
        if agreeing:
            return Tracked(agreeing[0], f"tracking departed {_departure(agreeing[0].pose, prior_pose)} from the "
                                        f"prior (gate {gate[0]:.2f} m / {gate[1]:.1f} deg), confirmed from {name}")
        healthy.append(retry)
    if first.reason is None:
        first.reason = (f"tracking jump: {_departure(first.pose, prior_pose)} from the prior (gate {gate[0]:.2f} m / "
                        f"{gate[1]:.1f} deg), not confirmed from a second seed")
    return Tracked(first)
