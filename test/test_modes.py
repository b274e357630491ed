"""dbenet_core.modes: the alternatives of an estimate in a repeated structure.

A corridor whose floor repeats every 2 m, except for a stretch of its own: every descriptor match
of the repeated part points one period further along (a repeated structure matches its aliases
alike), so RANSAC and the correspondences' second mode know only the alias. The overlap scan
along the corridor finds the right place, where the unrepeated stretch fits too.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dbenet_core.config import RefineConfig
from dbenet_core.estimation import fit_pose
from dbenet_core.geometry import invert_transform, make_transform, transform_errors, transform_points
from dbenet_core.modes import alias_poses, shift_overlaps, strongest_mode
from dbenet_core.presets import with_voxel_size
from dbenet_core.ransac import ransac

from terrain import KNOWN_MOTION, fpfh_config

PERIOD, STEP = 2.0, 0.1
SHIFT = make_transform(np.eye(3), [PERIOD, 0.0, 0.0])


def corridor(unique: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Grid points (metres) of a 12 x 4 m floor with bumps repeating every 2 m along x, except
    over ``unique`` (x range) where the bumps are the corridor's own, and walls at y = 0 and 4 m;
    and whether each point belongs to the repeated part."""
    layout = np.random.default_rng(5)
    tile = layout.uniform(0, [PERIOD, 4], (8, 2)), layout.uniform(0.15, 0.35, 8), layout.uniform(0.2, 0.6, 8)
    own = layout.uniform([unique[0], 0], [unique[1], 4], (8, 2)), layout.uniform(0.15, 0.35, 8), layout.uniform(0.2, 0.6, 8)
    x, y = np.meshgrid(np.arange(0, 12 + STEP / 2, STEP), np.arange(0, 4 + STEP / 2, STEP), indexing="ij")
    xy = np.column_stack([x.ravel(), y.ravel()])
    repeated = (xy[:, 0] < unique[0]) | (xy[:, 0] > unique[1])

    def bumps(points, centres, widths, heights, periodic):
        offsets = points[:, None, :] - centres[None]
        if periodic:
            offsets[..., 0] = (offsets[..., 0] + PERIOD / 2) % PERIOD - PERIOD / 2
        return (heights * np.exp(-(offsets**2).sum(axis=-1) / (2 * widths**2))).sum(axis=1)

    z = np.where(repeated, bumps(xy, *tile, True), bumps(xy, *own, False))
    wx, wz = np.meshgrid(np.arange(0, 12 + STEP / 2, STEP), np.arange(0.2, 2.0, STEP), indexing="ij")
    walls = [np.column_stack([wx.ravel(), np.full(wx.size, side), wz.ravel()]) for side in (0.0, 4.0)]
    points = np.concatenate([np.column_stack([xy, z])] + walls)
    return points, np.concatenate([repeated, np.ones(2 * wx.size, dtype=bool)])


def aliased_pair(unique: tuple[float, float]):
    """The corridor as the target, its stretch x in [3, 11] m as the source (in a frame moved by
    ``KNOWN_MOTION``), and correspondences from every repeated source point to the target point
    one period further along x."""
    target, repeated = corridor(unique)
    keys = {tuple(np.round(point, 3)): row for row, point in enumerate(target)}
    rows = np.flatnonzero((target[:, 0] >= 3.0) & (target[:, 0] <= 11.0))
    pairs = [(index, keys[tuple(np.round(target[row] + [PERIOD, 0, 0], 3))]) for index, row in enumerate(rows)
             if repeated[row] and tuple(np.round(target[row] + [PERIOD, 0, 0], 3)) in keys]
    pairs = np.array(pairs)
    source = transform_points(target[rows], invert_transform(KNOWN_MOTION))
    return source, target, pairs


def refined_config():
    config = with_voxel_size(fpfh_config(), STEP)
    return config.replace(refine=RefineConfig(method="point_to_plane"),
                          ransac=dataclasses.replace(config.ransac, max_iterations=2000))


@pytest.fixture(scope="module")
def aliased():
    source, target, pairs = aliased_pair(unique=(5.0, 9.0))
    config = refined_config()
    source_matched, target_matched = source[pairs[:, 0]], target[pairs[:, 1]]
    estimate = ransac(source_matched, target_matched, config)
    fit = fit_pose(source, target, source_matched, target_matched, [estimate.transformation], config)
    return source, target, source_matched, target_matched, estimate, fit, config


def test_the_correspondences_know_only_the_alias(aliased):
    *_, fit, _ = aliased
    rotation, translation = transform_errors(fit.transformation, SHIFT @ KNOWN_MOTION)
    assert rotation < 0.5 and translation < 0.05, "RANSAC and ICP settle one period off"


def test_the_scan_along_the_corridor_finds_the_right_place(aliased):
    source, target, *_, fit, config = aliased
    poses = alias_poses(fit, source, target, config)
    assert min(transform_errors(pose, KNOWN_MOTION)[1] for pose in poses) < 2 * config.ransac_distance


def test_the_right_place_overlaps_more_and_becomes_the_estimate(aliased):
    """The unrepeated stretch fits only at the right place: its overlap wins and the alias's is
    measured against it (below 1, above chance)."""
    source, target, source_matched, target_matched, estimate, fit, config = aliased
    best, ambiguity = strongest_mode(fit, source, target, source_matched, target_matched, estimate, config)
    rotation, translation = transform_errors(best.transformation, KNOWN_MOTION)
    assert rotation < 0.5 and translation < 0.05
    assert best.fitness > fit.fitness
    assert 0.3 < ambiguity < 0.9


def test_a_corridor_without_a_stretch_of_its_own_is_ambiguous():
    """Repeated everywhere (the 'own' stretch empty), every place fits as well: the ambiguity is
    about 1, whichever place is kept."""
    source, target, pairs = aliased_pair(unique=(20.0, 20.0))
    config = refined_config()
    source_matched, target_matched = source[pairs[:, 0]], target[pairs[:, 1]]
    estimate = ransac(source_matched, target_matched, config)
    fit = fit_pose(source, target, source_matched, target_matched, [estimate.transformation], config)
    _, ambiguity = strongest_mode(fit, source, target, source_matched, target_matched, estimate, config)
    assert ambiguity > 0.95


def test_shift_overlaps_are_the_counts_of_every_shift():
    """The FFT's counts are exact: each shift's count of source cells on target cells, as counted
    one shift at a time (repeated cells count once)."""
    rng = np.random.default_rng(3)
    source, target = rng.integers(0, [7, 5, 3], (40, 3)), rng.integers(0, [6, 8, 3], (50, 3))
    overlap, shifts = shift_overlaps(np.concatenate([source, source[:5]]), target)
    occupied = {tuple(cell) for cell in target}
    source_cells = {tuple(cell) for cell in source}
    counted = {(dx, dy): sum((x + dx, y + dy, z) in occupied for x, y, z in source_cells)
               for dx in range(-8, 9) for dy in range(-8, 9)}
    by_shift = dict(zip(map(tuple, shifts), overlap.ravel()))
    assert all(by_shift.get(shift, 0.0) == count for shift, count in counted.items())
    assert set(by_shift.values()) <= set(counted.values()) | {0.0}


def test_a_plateau_of_equal_overlaps_is_one_alias():
    """Two shifts one cell apart that lay the source equally well (a wall of twice the source's
    length) are one peak, the first in x-major order, not two alternatives."""
    config = with_voxel_size(fpfh_config(), 0.5)
    cell = 2.0 * config.ransac_distance
    wall = np.column_stack([np.arange(0, 4) * cell, np.zeros(4), np.zeros(4)]) + cell / 2
    target = np.concatenate([wall, wall + [20 * cell, 0, 0], wall + [21 * cell, 0, 0]])
    fit = fit_pose(wall, target, wall, wall, [np.eye(4)], config)
    poses = alias_poses(fit, wall, target, config)
    shifts = [round(pose[0, 3] / cell) for pose in poses]
    assert shifts[0] == 20 and 21 not in shifts
