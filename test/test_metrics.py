"""Metrics against hand-computed cases, and the 3DMatch gt.log / gt.info readers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dbenet_core.datasets.threedmatch import (
    GroundTruthPair,
    ThreeDMatchError,
    ThreeDMatchTest,
    read_gt_info,
    read_gt_log,
    write_ground_truth,
)
from dbenet_core.estimation import point_to_point_information
from dbenet_core.evaluation.metrics import (
    PairOutcome,
    absolute_trajectory_error,
    feature_match_recall,
    inlier_ratio,
    kitti_errors,
    kitti_success,
    registration_recall,
    relative_pose_error,
    threedmatch_rmse_squared,
    umeyama_alignment,
)
from dbenet_core.geometry import make_transform, transform_points


def rotation_z(degrees: float) -> np.ndarray:
    return Rotation.from_euler("z", degrees, degrees=True).as_matrix()


def test_kitti_errors_of_a_known_rotation_and_translation():
    truth = make_transform(rotation_z(10.0), [10.0, 0.0, 0.0])
    estimate = make_transform(rotation_z(13.0), [10.0, 0.3, 0.4])
    rte, rre = kitti_errors(estimate, truth)
    assert rte == pytest.approx(0.5) and rre == pytest.approx(3.0)
    assert kitti_success(rte, rre) and not kitti_success(2.5, 1.0) and not kitti_success(0.1, 5.0)


def test_inlier_ratio_and_feature_match_recall():
    truth = make_transform(rotation_z(90.0), [1.0, 0.0, 0.0])
    source = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [2.0, 0.0, 0.0]])
    target = transform_points(source, truth) + np.array([[0.05, 0, 0], [0, 0.09, 0], [0, 0, 0.0], [0.2, 0, 0]])
    assert inlier_ratio(source, target, truth) == pytest.approx(0.75)
    assert inlier_ratio(source[:0], target[:0], truth) == 0.0
    assert feature_match_recall([0.01, 0.06, 0.2]) == pytest.approx(2 / 3)
    assert feature_match_recall([0.05]) == 0.0


def test_threedmatch_rmse_proxy_by_hand():
    information = np.diag([100.0, 100.0, 100.0, 40.0, 50.0, 60.0])
    translated = make_transform(np.eye(3), [0.1, 0.2, 0.0])
    assert threedmatch_rmse_squared(translated, np.eye(4), information) == pytest.approx(0.05)
    turned = make_transform(rotation_z(30.0), [0.0, 0.0, 0.0])
    assert threedmatch_rmse_squared(turned, np.eye(4), information) == pytest.approx(60.0 * np.sin(np.radians(15.0)) ** 2 / 100.0)
    truth = make_transform(rotation_z(50.0), [1.0, 2.0, 3.0])
    assert threedmatch_rmse_squared(truth, truth, information) == pytest.approx(0.0, abs=1e-20)


def test_threedmatch_rmse_proxy_measures_translation_exactly_and_half_the_rotation():
    points = np.random.default_rng(0).uniform(-1.0, 1.0, (500, 3))
    information = point_to_point_information(points)
    truth = make_transform(rotation_z(40.0), [0.5, 0.0, 0.2])
    rotation_vector = np.array([0.01, -0.02, 0.015])

    def mean_squared_displacement(error: np.ndarray) -> float:
        return float(np.mean(np.sum((transform_points(points, error) - points) ** 2, axis=1)))

    shift = make_transform(np.eye(3), [0.03, -0.02, 0.01])
    assert threedmatch_rmse_squared(truth @ shift, truth, information) == pytest.approx(mean_squared_displacement(shift))
    turn = make_transform(Rotation.from_rotvec(rotation_vector).as_matrix(), [0.0, 0.0, 0.0])
    half_turn = make_transform(Rotation.from_rotvec(rotation_vector / 2).as_matrix(), [0.0, 0.0, 0.0])
    assert threedmatch_rmse_squared(truth @ turn, truth, information) == pytest.approx(mean_squared_displacement(half_turn), rel=0.01)


def test_gt_info_convention_matches_the_real_files(shared_data):
    """The information of the overlap of the real pair 0-5 is close to its gt.info entry."""
    root = shared_data / "3dmatch"
    target = np.load(root / "redkitchen_0_5" / "cloud_bin_0.npy")
    source = np.load(root / "redkitchen_0_5" / "cloud_bin_5.npy")
    truth = np.loadtxt(root / "redkitchen_0_5" / "gt_T_5_to_0.txt", comments="#")
    distances, _ = cKDTree(transform_points(source, truth)).query(target)
    computed = point_to_point_information(target[distances < 0.05])
    official = read_gt_info(root / "benchmarks" / "3DMatch" / "7-scenes-redkitchen" / "gt.info")[(0, 5)]
    np.testing.assert_allclose(computed / computed[0, 0], official / official[0, 0], atol=0.6)


def test_registration_recall_skips_consecutive_pairs_and_averages_scenes(tmp_path):
    good, bad = make_transform(np.eye(3), [0.05, 0.0, 0.0]), make_transform(np.eye(3), [0.5, 0.0, 0.0])
    information = np.eye(6)
    scenes = {
        "kitchen": [(0, 1, bad), (0, 2, good), (0, 3, bad), (1, 3, good)],
        "office": [(2, 5, good)],
    }
    for scene, pairs in scenes.items():
        write_ground_truth(tmp_path / scene, [GroundTruthPair(scene, i, j, 6, np.eye(4), information) for i, j, _ in pairs])
    outcomes = []
    for scene, pairs in scenes.items():
        logged = read_gt_log(tmp_path / scene / "gt.log", scene)
        infos = read_gt_info(tmp_path / scene / "gt.info")
        for pair, (_, _, estimate) in zip(logged, pairs):
            rmse_squared = threedmatch_rmse_squared(estimate, pair.transformation, infos[(pair.i, pair.j)])
            outcomes.append(PairOutcome(scene, pair.i, pair.j, 0.5, rmse_squared, 0.0, 0.0))
    recall, per_scene = registration_recall(outcomes)
    assert per_scene == {"kitchen": pytest.approx(2 / 3), "office": 1.0}
    assert recall == pytest.approx((2 / 3 + 1.0) / 2)


def test_gt_files_round_trip_and_reject_malformed(tmp_path):
    transform = make_transform(rotation_z(12.0), [0.1, -0.2, 0.3])
    information = np.arange(36, dtype=float).reshape(6, 6)
    write_ground_truth(tmp_path, [GroundTruthPair("s", 0, 4, 9, transform, information)])
    (pair,) = read_gt_log(tmp_path / "gt.log")
    assert (pair.i, pair.j, pair.num_fragments) == (0, 4, 9)
    np.testing.assert_allclose(pair.transformation, transform, rtol=1e-7)
    np.testing.assert_allclose(read_gt_info(tmp_path / "gt.info")[(0, 4)], information, rtol=1e-7)
    (tmp_path / "bad.log").write_text("0 1 3\n1 0 0 0\n0 1 0 0\n")
    with pytest.raises(ThreeDMatchError, match="bad.log"):
        read_gt_log(tmp_path / "bad.log")
    (tmp_path / "text.log").write_text("a b c\n" + "1 0 0 0\n" * 4)
    with pytest.raises(ThreeDMatchError, match="not numeric"):
        read_gt_log(tmp_path / "text.log")


def test_real_benchmark_files_are_read(shared_data):
    dataset = ThreeDMatchTest(shared_data / "3dmatch", "3DMatch")
    assert len(dataset.scenes) == 8
    pairs = dataset.pairs("7-scenes-redkitchen")
    pair = next(p for p in pairs if (p.i, p.j) == (0, 5))
    expected = np.loadtxt(shared_data / "3dmatch" / "redkitchen_0_5" / "gt_T_5_to_0.txt", comments="#")
    np.testing.assert_allclose(pair.transformation, expected, atol=1e-8)
    assert pair.information is not None and pair.information[0, 0] > 0
    assert all(p.information is not None for p in pairs)
    assert len(ThreeDMatchTest(shared_data / "3dmatch", "3DLoMatch").pairs("7-scenes-redkitchen")) > 0


def test_umeyama_recovers_rigid_and_similarity_alignment():
    points = np.random.default_rng(1).normal(size=(50, 3))
    transform = make_transform(rotation_z(35.0), [1.0, -2.0, 0.5])
    alignment, scale = umeyama_alignment(points, transform_points(points, transform))
    np.testing.assert_allclose(alignment, transform, atol=1e-10)
    assert scale == 1.0
    alignment, scale = umeyama_alignment(points, 2.5 * transform_points(points, transform), with_scale=True)
    assert scale == pytest.approx(2.5)
    np.testing.assert_allclose(alignment, make_transform(rotation_z(35.0), [2.5, -5.0, 1.25]), atol=1e-10)


def _trajectory(steps: int, step: np.ndarray) -> np.ndarray:
    return np.stack([np.linalg.matrix_power(step, index) for index in range(steps)])


def test_absolute_trajectory_error_with_and_without_alignment():
    truth = _trajectory(10, make_transform(rotation_z(5.0), [1.0, 0.0, 0.0]))
    offset = make_transform(rotation_z(20.0), [3.0, 1.0, 0.0])
    estimate = offset @ truth
    assert absolute_trajectory_error(estimate, truth, align="se3").rmse == pytest.approx(0.0, abs=1e-9)
    unaligned = absolute_trajectory_error(estimate, truth, align="none")
    expected = np.linalg.norm(transform_points(truth[:, :3, 3], offset) - truth[:, :3, 3], axis=1)
    assert unaligned.rmse == pytest.approx(np.sqrt(np.mean(expected**2))) and unaligned.count == 10
    scaled = truth.copy()
    scaled[:, :3, 3] *= 0.5
    assert absolute_trajectory_error(scaled, truth, align="sim3").rmse == pytest.approx(0.0, abs=1e-9)
    assert absolute_trajectory_error(scaled, truth, align="se3").rmse > 0.5
    with pytest.raises(ValueError, match="alignment"):
        absolute_trajectory_error(estimate, truth, align="affine")


def test_relative_pose_error_of_a_constant_drift():
    truth = _trajectory(6, make_transform(np.eye(3), [1.0, 0.0, 0.0]))
    estimate = _trajectory(6, make_transform(rotation_z(2.0), [1.1, 0.0, 0.0]))
    translation, rotation = relative_pose_error(estimate, truth)
    assert translation.count == 5
    assert translation.mean == pytest.approx(0.1) and rotation.mean == pytest.approx(2.0)
    translation_2, rotation_2 = relative_pose_error(estimate, truth, delta=2)
    assert translation_2.count == 4 and rotation_2.mean == pytest.approx(4.0)
    with pytest.raises(ValueError, match="equal length"):
        relative_pose_error(estimate[:3], truth)
