"""Registration core: io, geometry, matching, estimation, register() and Odometry on synthetic scenes
with known motion (FPFH descriptor), plus the DBENet descriptor path with a random network."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dbenet_core.checkpoints import save_checkpoint
from dbenet_core.config import (
    GateConfig,
    MatchConfig,
    OdometryConfig,
    RansacConfig,
    RefineConfig,
    RegistrationConfig,
    indoor,
    with_voxel_size,
)
from dbenet_core.estimation import (
    UNKNOWN_VARIANCE,
    check_gates,
    covariance_from_information,
    open3d_to_xyzrpy,
    point_to_point_information,
)
from dbenet_core.geometry import (
    crop_range,
    invert_transform,
    make_transform,
    random_sample_indices,
    rotation_angle_deg,
    rotation_to_quaternion,
    scale_motion,
    transform_errors,
    transform_points,
    voxel_downsample,
)
from dbenet_core.io import PointCloudIOError, read_points, read_transform, write_points
from dbenet_core import matching
from dbenet_core.matching import correspondences, match_features
from dbenet_core.model import ModelConfig, build_model
from dbenet_core.ransac import distinct_samples, ransac, required_iterations, rigid_fit
from dbenet_core.odometry import Odometry
from dbenet_core.registration import RegistrationError, compute_features, register, register_features

VOXEL = 0.08


def fpfh_config(**sections) -> RegistrationConfig:
    """Indoor preset at 8 cm voxels with the FPFH descriptor (no network weights needed)."""
    config = with_voxel_size(indoor(), VOXEL)
    return config.replace(descriptor=dataclasses.replace(config.descriptor, name="fpfh"), **sections)


def synthetic_terrain(layout_seed: int = 0, sample_seed: int = 1, count: int = 10000) -> np.ndarray:
    """A 4 x 4 m height field of 25 Gaussian bumps sampled at ``count`` random points: the same
    layout seed gives the same surface, the sample seed different points on it. Metres, own frame."""
    layout = np.random.default_rng(layout_seed)
    centres, widths, heights = layout.uniform(0, 4, (25, 2)), layout.uniform(0.15, 0.5, 25), layout.uniform(-0.4, 0.6, 25)
    xy = np.random.default_rng(sample_seed).uniform(0, 4, (count, 2))
    squared_distances = ((xy[:, None, :] - centres[None]) ** 2).sum(axis=-1)
    z = (heights * np.exp(-squared_distances / (2 * widths**2))).sum(axis=1)
    return np.column_stack([xy, z]).astype(np.float32)


KNOWN_MOTION = make_transform(Rotation.from_euler("zyx", [25.0, 5.0, -4.0], degrees=True).as_matrix(), [0.4, -0.2, 0.1])


@pytest.fixture(scope="module")
def terrain_pair() -> tuple[np.ndarray, np.ndarray]:
    """(source, target) clouds of the terrain: target in the terrain frame, source in a frame moved by
    KNOWN_MOTION (T_target_source) with 2 mm noise and independent sampling."""
    target = synthetic_terrain(sample_seed=1)
    source = synthetic_terrain(sample_seed=3)
    source = transform_points(source + np.random.default_rng(2).normal(scale=0.002, size=source.shape), invert_transform(KNOWN_MOTION))
    return source.astype(np.float32), target


@pytest.fixture(scope="module")
def terrain_features(terrain_pair):
    """FPFH features of the terrain pair, computed once for the tests that vary only the estimation."""
    return tuple(compute_features(points, fpfh_config()) for points in terrain_pair)


# ---- io and geometry -------------------------------------------------------------------------

def test_read_points_formats_round_trip(tmp_path):
    points = np.random.default_rng(0).random((50, 3)).astype(np.float32)
    np.save(tmp_path / "cloud.npy", np.hstack([points, np.ones((50, 2), np.float32)]))
    np.hstack([points, np.zeros((50, 1), np.float32)]).tofile(tmp_path / "scan.bin")
    write_points(tmp_path / "cloud.ply", points)
    import open3d as o3d

    o3d.io.write_point_cloud(str(tmp_path / "cloud.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64))))
    for name in ("cloud.npy", "scan.bin", "cloud.ply", "cloud.pcd"):
        read = read_points(tmp_path / name)
        assert read.dtype == np.float32 and read.shape == (50, 3), name
        np.testing.assert_allclose(read, points, atol=1e-6, err_msg=name)


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("missing.ply", None, "no such file"),
        ("cloud.xyz", b"1 2 3\n", "unsupported point-cloud type"),
        ("flat.npy", np.zeros(6), "N x 3"),
        ("text.npy", np.array([["a", "b", "c"]]), "numeric"),
        ("broken.npy", b"not numpy", "not a readable .npy"),
        ("short.bin", b"\0" * 20, "not a whole number of KITTI points"),
        ("empty.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n", "no points"),
    ],
)
def test_read_points_rejects_bad_files_with_a_named_reason(tmp_path, name, content, message):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        np.save(path, content)
    with pytest.raises(PointCloudIOError, match=message) as error:
        read_points(path)
    assert name in str(error.value)


def test_read_transform_accepts_4x4_and_kitti_rows_and_rejects_others(tmp_path):
    (tmp_path / "full.txt").write_text("# comment\n" + "\n".join(" ".join(map(str, row)) for row in KNOWN_MOTION))
    (tmp_path / "row.txt").write_text(" ".join(map(str, KNOWN_MOTION[:3].ravel())))
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    np.testing.assert_allclose(read_transform(tmp_path / "full.txt"), KNOWN_MOTION)
    np.testing.assert_allclose(read_transform(tmp_path / "row.txt"), KNOWN_MOTION)
    with pytest.raises(PointCloudIOError, match="expected a 4x4"):
        read_transform(tmp_path / "bad.txt")


def test_read_transform_projects_nearly_orthonormal_rotations_and_rejects_others(tmp_path):
    rounded = KNOWN_MOTION.copy()
    rounded[:3, :3] += np.random.default_rng(0).normal(scale=1e-4, size=(3, 3))
    np.save(tmp_path / "rounded.npy", rounded)
    projected = read_transform(tmp_path / "rounded.npy")
    np.testing.assert_allclose(projected[:3, :3].T @ projected[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(projected[:3, :3]) == pytest.approx(1.0)
    assert transform_errors(projected, KNOWN_MOTION)[0] < 0.05
    np.testing.assert_array_equal(projected[:3, 3], KNOWN_MOTION[:3, 3])
    for name, block in (("scaled", 2.0 * np.eye(3)), ("mirrored", np.diag([1.0, 1.0, -1.0]))):
        np.save(tmp_path / f"{name}.npy", make_transform(block, np.zeros(3)))
        with pytest.raises(PointCloudIOError, match="not a rotation"):
            read_transform(tmp_path / f"{name}.npy")


def test_rotation_to_quaternion_has_non_negative_w_and_round_trips():
    for rotvec in ([0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [0.0, 0.0, np.pi - 1e-3], [2.0, 1.0, -1.5]):
        rotation = Rotation.from_rotvec(rotvec).as_matrix()
        quaternion = rotation_to_quaternion(rotation)
        assert quaternion[3] >= 0.0 and np.linalg.norm(quaternion) == pytest.approx(1.0)
        np.testing.assert_allclose(Rotation.from_quat(quaternion).as_matrix(), rotation, atol=1e-12)


def test_geometry_helpers():
    points = np.array([[1.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 50.0]])
    moved = transform_points(points, KNOWN_MOTION)
    np.testing.assert_allclose(transform_points(moved, invert_transform(KNOWN_MOTION)), points, atol=1e-12)
    np.testing.assert_allclose(invert_transform(KNOWN_MOTION) @ KNOWN_MOTION, np.eye(4), atol=1e-12)
    assert crop_range(points, 2.0, 10.0).tolist() == [[0.0, 5.0, 0.0]]
    grid = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.31, 0.0, 0.0]])
    assert len(voxel_downsample(grid, 0.1).points) == 2
    rotation_error, translation_error = transform_errors(KNOWN_MOTION, np.eye(4))
    assert rotation_error == pytest.approx(np.degrees(Rotation.from_matrix(KNOWN_MOTION[:3, :3]).magnitude()))
    assert translation_error == pytest.approx(np.linalg.norm([0.4, -0.2, 0.1]))


# ---- matching ----------------------------------------------------------------------------------

def test_mutual_matching_keeps_only_mutual_nearest_neighbours():
    source = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.9, 0.1]], np.float32)
    target = np.array([[0.0, 1.05], [1.0, 0.05], [0.05, 0.0]], np.float32)
    source_indices, target_indices = match_features(source, target, mutual=True)
    assert list(zip(source_indices, target_indices)) == [(0, 2), (1, 1), (2, 0)]
    all_source, all_target = match_features(source, target, mutual=False)
    assert list(zip(all_source, all_target)) == [(0, 2), (1, 1), (2, 0), (3, 1)]


def _brute_force_nearest(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    distances = np.linalg.norm(queries.astype(np.float64)[:, None] - database.astype(np.float64)[None], axis=2)
    return distances.argmin(axis=1)


@pytest.mark.parametrize("kind", ["unit", "histogram"])
def test_blocked_nearest_neighbours_are_exact_in_both_directions(kind, monkeypatch):
    """Blocks smaller than the database (several blocks, a ragged last one) give the exact
    neighbours both ways; FPFH-like histograms (norm ~100, near-duplicates 1e-3 apart, where
    float32 expansion cancels) are still exact because they are matched in float64."""
    rng = np.random.default_rng(3)
    if kind == "unit":
        queries, database = rng.normal(size=(301, 32)), rng.normal(size=(257, 32))
        queries /= np.linalg.norm(queries, axis=1, keepdims=True)
        database /= np.linalg.norm(database, axis=1, keepdims=True)
    else:
        database = rng.random((257, 33)) * 30.0
        queries = database[rng.integers(0, 257, 301)] + rng.normal(scale=1e-3, size=(301, 33))
    queries, database = queries.astype(np.float32), database.astype(np.float32)
    monkeypatch.setattr(matching, "BLOCK_ELEMENTS", 257 * 40)
    forward, backward = matching.nearest_neighbour_pairs(queries, database)
    assert np.array_equal(forward, _brute_force_nearest(queries, database))
    assert np.array_equal(backward, _brute_force_nearest(database, queries))


def test_matching_rejects_descriptors_of_different_widths_or_non_finite_values():
    with pytest.raises(ValueError, match="one width"):
        matching.nearest_neighbour_pairs(np.zeros((3, 32), np.float32), np.zeros((3, 33), np.float32))
    with pytest.raises(ValueError, match="one width"):
        match_features(np.zeros((0, 32), np.float32), np.zeros((3, 33), np.float32))
    poisoned = np.eye(4, dtype=np.float32)
    poisoned[0, 0] = np.nan
    with pytest.raises(ValueError, match="queries: descriptors hold NaN"):
        match_features(poisoned, np.eye(4, dtype=np.float32))


def test_float64_descriptors_keep_their_precision():
    """Two float64 rows 1e-6 apart at value 50 would tie after a cast to float32."""
    database = np.array([[50.0, 0.0], [50.0 + 2e-6, 0.0]])
    queries = np.array([[50.0 + 1.6e-6, 0.0]])
    forward, _ = matching.nearest_neighbour_pairs(queries, database)
    assert forward.tolist() == [1]


def test_keypoint_sampling_is_seeded_and_bounded():
    first = random_sample_indices(1000, 100, seed=4)
    assert len(first) == 100 and len(set(first)) == 100 and np.all(np.diff(first) > 0)
    assert np.array_equal(first, random_sample_indices(1000, 100, seed=4))
    assert not np.array_equal(first, random_sample_indices(1000, 100, seed=5))
    assert np.array_equal(random_sample_indices(50, 100), np.arange(50))
    descriptors = np.random.default_rng(0).random((1000, 8)).astype(np.float32)
    source_indices, target_indices = correspondences(descriptors, descriptors, MatchConfig(num_keypoints=100, seed=4))
    assert np.array_equal(source_indices, first) and np.array_equal(target_indices, first)


# ---- estimation --------------------------------------------------------------------------------

def test_point_to_point_information_matches_open3d_in_xyz_rpy_order():
    import open3d as o3d

    points = np.random.default_rng(0).random((200, 3)) * [2.0, 1.0, 0.5] + [1.0, -3.0, 0.2]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    open3d_information = o3d.pipelines.registration.get_information_matrix_from_point_clouds(cloud, cloud, 0.01, np.eye(4))
    np.testing.assert_allclose(point_to_point_information(points), open3d_to_xyzrpy(open3d_information), rtol=1e-9, atol=1e-9)
    information = point_to_point_information(points)
    assert np.allclose(information[:3, :3], 200 * np.eye(3))
    covariance = covariance_from_information(information, inlier_rmse=0.01, num_points=200)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)
    assert covariance[0, 0] == pytest.approx(1e-4 * np.linalg.inv(information)[0, 0], rel=1e-6)


def test_degenerate_covariance_is_capped_and_stays_positive_definite():
    collinear = np.array([[-1.0, 0.5, 0.0], [0.0, 0.5, 0.0], [1.0, 0.5, 0.0]])  # rotation about the line is free
    covariance = covariance_from_information(point_to_point_information(collinear), inlier_rmse=0.5, num_points=3)
    variances = np.linalg.eigvalsh(covariance)
    assert variances.min() > 0 and variances.max() <= UNKNOWN_VARIANCE * (1 + 1e-9)
    np.testing.assert_allclose(covariance, covariance.T)


def test_required_iterations_follows_the_ransac_formula():
    assert required_iterations(0.5, 3, 0.999) == pytest.approx(np.log(0.001) / np.log(1 - 0.125))
    assert required_iterations(0.0, 3, 0.999) == np.inf
    assert required_iterations(0.5, 3, 1.0) == np.inf, "confidence 1: run to the cap, never log(0)"
    assert required_iterations(0.5, 3, 0.0) == 0.0
    with pytest.raises(ValueError, match="ransac.confidence"):
        RansacConfig(confidence=1.5)


def outlier_correspondences(count: int, inlier_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(source, target, inlier flags): ``count`` correspondences in a 10 m box, a fraction related by
    KNOWN_MOTION with 5 mm noise, the rest random pairs."""
    rng = np.random.default_rng(seed)
    source = rng.uniform(-5.0, 5.0, (count, 3))
    target = rng.uniform(-5.0, 5.0, (count, 3))
    inliers = np.zeros(count, dtype=bool)
    inliers[: int(round(inlier_fraction * count))] = True
    target[inliers] = transform_points(source[inliers], KNOWN_MOTION) + rng.normal(scale=0.005, size=(int(inliers.sum()), 3))
    return source, target, inliers


def ransac_config(**options) -> RegistrationConfig:
    """Indoor preset at 8 cm voxels: RANSAC inlier distance 0.12 m."""
    config = fpfh_config()
    return config.replace(ransac=dataclasses.replace(config.ransac, **options))


@pytest.mark.parametrize("ransac_n", [3, 4])
def test_ransac_finds_the_motion_among_outliers_and_stops_at_its_confidence(ransac_n):
    source, target, inliers = outlier_correspondences(2000, 0.15)
    estimate = ransac(source, target, ransac_config(ransac_n=ransac_n))
    rotation_error, translation_error = transform_errors(estimate.transformation, KNOWN_MOTION)
    assert rotation_error < 0.5 and translation_error < 0.02
    assert estimate.inlier_mask[inliers].mean() > 0.99 and estimate.inlier_mask[~inliers].mean() < 0.01
    assert estimate.converged
    needed = required_iterations(0.15, ransac_n, 0.999)
    assert needed <= estimate.iterations < 100_000


def test_ransac_is_reproducible_per_seed_and_independent_of_threads():
    source, target, _ = outlier_correspondences(1500, 0.05)
    config = ransac_config(max_iterations=20_000)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = ransac(source, target, config)
        torch.set_num_threads(2)
        double = ransac(source, target, config)
    finally:
        torch.set_num_threads(threads)
    assert np.array_equal(single.transformation, double.transformation) and single.iterations == double.iterations
    other_seed = ransac(source, target, ransac_config(max_iterations=20_000, seed=1))
    assert not np.array_equal(other_seed.transformation, single.transformation)


def test_ransac_without_a_consistent_motion_runs_to_its_cap_and_says_so():
    source, target, _ = outlier_correspondences(300, 0.0)
    estimate = ransac(source, target, ransac_config(max_iterations=3000))
    assert estimate.iterations == 3000 and not estimate.converged
    assert estimate.inlier_mask.sum() < 10


def test_ransac_rejects_too_few_or_mismatched_correspondences():
    points = np.zeros((2, 3))
    with pytest.raises(ValueError, match="ransac_n"):
        ransac(points, points, ransac_config())
    with pytest.raises(ValueError, match="ransac_n"):
        ransac(np.zeros((5, 3)), np.zeros((4, 3)), ransac_config())


def test_distinct_samples_are_distinct_and_uniform():
    samples = distinct_samples(5, 3, 60_000, torch.Generator().manual_seed(0)).numpy()
    assert samples.min() == 0 and samples.max() == 4
    assert all(len(set(row)) == 3 for row in samples[:2000])
    assert (np.sort(samples, axis=1)[:, 1:] != np.sort(samples, axis=1)[:, :-1]).all()
    for column in range(3):
        frequencies = np.bincount(samples[:, column], minlength=5) / len(samples)
        assert np.allclose(frequencies, 0.2, atol=0.01)
    ordered = {tuple(row) for row in samples}
    assert len(ordered) == 5 * 4 * 3


def test_rigid_fit_recovers_rotations_without_reflections():
    rng = np.random.default_rng(4)
    source = rng.normal(size=(6, 5, 3))
    source[3, :, 2] = 0.0
    moved = transform_points(source.reshape(-1, 3), KNOWN_MOTION).reshape(source.shape)
    rotations, translations = rigid_fit(torch.from_numpy(source), torch.from_numpy(moved))
    assert np.allclose(rotations.numpy(), KNOWN_MOTION[:3, :3], atol=1e-9)
    assert np.allclose(translations.numpy(), KNOWN_MOTION[:3, 3], atol=1e-9)
    assert np.allclose(np.linalg.det(rotations.numpy()), 1.0)


def test_gates_name_the_failing_gate():
    config = fpfh_config(gates=GateConfig(min_inliers=10, min_fitness=0.2, max_translation=0.5, max_rotation_deg=10.0))
    step = make_transform(np.eye(3), [0.3, 0.0, 0.0])
    assert check_gates(50, 0.5, 0.01, step, None, config) is None
    assert "min_inliers" in check_gates(5, 0.5, 0.01, step, None, config)
    assert "min_fitness" in check_gates(50, 0.1, 0.01, step, None, config)
    assert "max_inlier_rmse" in check_gates(50, 0.5, 1.0, step, None, config)
    assert "max_translation" in check_gates(50, 0.5, 0.01, step @ step, np.eye(4), config)
    assert check_gates(50, 0.5, 0.01, step @ step, step, config) is None
    turn = make_transform(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    assert "max_rotation_deg" in check_gates(50, 0.5, 0.01, turn, np.eye(4), config)
    assert check_gates(50, 0.5, 0.01, turn @ step @ step, None, config) is None, "no prior: no jump gates"
    assert "finite" in check_gates(50, np.nan, 0.01, step, None, config)
    assert "finite" in check_gates(50, 0.5, 0.01, np.full((4, 4), np.nan), None, config)


# ---- register() --------------------------------------------------------------------------------

def test_register_features_recovers_a_known_motion(terrain_features):
    source_features, target_features = terrain_features
    result = register_features(source_features, target_features, fpfh_config())
    rotation_error, translation_error = transform_errors(result.transformation, KNOWN_MOTION)
    assert result.accepted and result.reason is None
    assert rotation_error < 3.0 and translation_error < 0.1
    assert result.num_inliers == int(result.inlier_mask.sum()) >= 30
    assert result.source_keypoints is source_features.keypoints and result.target_keypoints is target_features.keypoints
    pairs = result.correspondences
    assert pairs.dtype == np.int64 and pairs.shape == (result.num_correspondences, 2) == (len(result.inlier_mask), 2)
    assert pairs[:, 0].max() < len(source_features.keypoints) and pairs[:, 1].max() < len(target_features.keypoints)
    assert len(np.unique(pairs[:, 0])) == len(pairs), "mutual matching: each source keypoint at most once"
    source_matched, target_matched = result.matched_points()
    moved = transform_points(source_matched[result.inlier_mask], result.transformation)
    assert np.all(np.linalg.norm(moved - target_matched[result.inlier_mask], axis=1) <= 1.5 * VOXEL + 1e-6)
    assert 0.3 < result.fitness <= 1.0 and 0.0 < result.inlier_rmse < 1.5 * VOXEL
    assert np.allclose(result.covariance, result.covariance.T) and np.all(np.linalg.eigvalsh(result.covariance) > 0)
    assert set(result.timings) >= {"matching", "ransac", "refine", "total"}
    summary = result.to_dict()
    assert summary["accepted"] is True and np.allclose(summary["transformation"], result.transformation)


def test_register_is_deterministic_with_a_fixed_seed_and_reuses_features(terrain_pair, terrain_features):
    first = register(*terrain_pair, fpfh_config())
    second = register_features(*terrain_features, fpfh_config())
    assert np.array_equal(first.transformation, second.transformation)
    assert np.array_equal(first.correspondences, second.correspondences) and first.num_inliers == second.num_inliers
    assert set(first.timings) >= {"features_source", "features_target", "matching", "ransac", "refine", "total"}
    assert first.timings["total"] >= first.timings["features_source"] + first.timings["features_target"]


def test_refinement_starts_from_the_prior_and_uses_icp_information(terrain_features):
    source_features, target_features = terrain_features
    refined = register_features(
        source_features, target_features, fpfh_config(refine=RefineConfig(method="point_to_plane")), prior=KNOWN_MOTION
    )
    rotation_error, translation_error = transform_errors(refined.transformation, KNOWN_MOTION)
    assert refined.accepted and rotation_error < 0.5 and translation_error < 0.01
    unrefined = register_features(source_features, target_features, fpfh_config())
    assert np.trace(refined.covariance[:3, :3]) < np.trace(unrefined.covariance[:3, :3])


def test_gate_rejection_is_reported_with_reason(terrain_features):
    source_features, target_features = terrain_features
    config = fpfh_config(gates=GateConfig(max_translation=0.1))
    result = register_features(source_features, target_features, config, np.eye(4))
    assert not result.accepted and result.reason.startswith("gate max_translation")
    assert register_features(source_features, target_features, config).accepted, "no prior: no jump gates"


def test_a_pair_a_million_metres_from_the_origin_registers_as_near_it(terrain_pair):
    """Map or UTM coordinates: both clouds moved 1e6 m give the same transform (seen from the
    moved frame) as the pair near the origin, where float32 points would be 6 cm apart. (FPFH
    normals face the frame's origin, now far away, so the matches differ; the estimate does not.)"""
    config = fpfh_config(refine=RefineConfig(method="point_to_plane"))
    offset = np.array([1.0e6, -1.0e6, 2.5e5])
    shift = make_transform(np.eye(3), offset)
    near = register(*terrain_pair, config)
    far = register(*(points.astype(np.float64) + offset for points in terrain_pair), config)
    assert near.accepted and far.accepted
    rotation_error, translation_error = transform_errors(invert_transform(shift) @ far.transformation @ shift, near.transformation)
    assert rotation_error < 1e-4 and translation_error < 1e-5
    assert transform_errors(invert_transform(shift) @ far.transformation @ shift, KNOWN_MOTION)[0] < 0.5
    np.testing.assert_allclose(far.source_keypoints - offset, near.source_keypoints, atol=1e-6)
    assert far.fitness == pytest.approx(near.fitness, abs=1e-3) and far.inlier_rmse == pytest.approx(near.inlier_rmse, rel=1e-3)
    np.testing.assert_allclose(far.covariance[3:, 3:], near.covariance[3:, 3:], rtol=1e-4)
    assert np.all(np.diag(far.covariance)[:3] > np.diag(near.covariance)[:3]), \
        "a rotation about the far origin moves the points: the translation variance grows"


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 3), np.float32), "empty"),
        (np.zeros((10, 2), np.float32), "N x 3"),
        (np.array([[0.0, 0.0, np.nan]] * 10, np.float32), "NaN or infinite"),
        (np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], np.float32), "RANSAC needs at least 3"),
    ],
)
def test_unusable_input_raises_registration_error(terrain_pair, points, message):
    with pytest.raises(RegistrationError, match=message) as error:
        register(points, terrain_pair[1], fpfh_config())
    assert str(error.value).startswith("source")


def test_range_crop_that_removes_everything_is_named():
    config = fpfh_config(voxel=dataclasses.replace(fpfh_config().voxel, min_range=100.0))
    with pytest.raises(RegistrationError, match="no points within range"):
        compute_features(synthetic_terrain(), config)


# ---- Odometry ----------------------------------------------------------------------------------

LEARNED = OdometryConfig(tracking="learned")


def _drive(frames: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Scans of the terrain from poses moving 0.15 m and 3 degrees per frame: (scans, T_odom_base poses)."""
    step = make_transform(Rotation.from_euler("z", 3.0, degrees=True).as_matrix(), [0.15, 0.05, 0.0])
    poses = [np.linalg.matrix_power(step, index) for index in range(frames)]
    scans = [transform_points(synthetic_terrain(sample_seed=10 + index), invert_transform(pose)) for index, pose in enumerate(poses)]
    return scans, poses


def test_odometry_tracks_a_drive():
    scans, poses = _drive(3)
    odometry = Odometry(fpfh_config(refine=RefineConfig(method="point_to_plane")), LEARNED)
    steps = [odometry.register_frame(scan) for scan in scans]
    assert steps[0].result is None and steps[0].accepted and not steps[0].reinitialized
    assert all(step.accepted and step.result is not None and step.estimator == "learned" for step in steps[1:])
    rotation_error, translation_error = transform_errors(odometry.pose, poses[-1])
    assert rotation_error < 0.5 and translation_error < 0.02
    odometry.reset()
    assert np.array_equal(odometry.pose, np.eye(4))


def test_odometry_reinitialises_after_consecutive_rejections():
    scans, _ = _drive(2)
    odometry = Odometry(fpfh_config(gates=GateConfig(min_inliers=10**6)),
                        OdometryConfig(tracking="learned", max_consecutive_rejections=2))
    steps = [odometry.register_frame(scan) for scan in (scans[0], scans[1], scans[1], scans[1])]
    assert [step.accepted for step in steps] == [True, False, False, False]
    assert [step.consecutive_rejections for step in steps] == [0, 1, 2, 0]
    assert steps[3].reinitialized and steps[3].result is None
    assert "min_inliers" in steps[1].result.reason
    assert all(np.array_equal(step.pose, np.eye(4)) for step in steps)


def test_stamped_frames_stretch_the_motion_prior_over_dropped_frames():
    scans, poses = _drive(6)
    # One frame moves 0.16 m and 3 deg: the gates pass one frame's deviation from the prior
    # (the first registration's prior is the identity), not two.
    config = fpfh_config(refine=RefineConfig(method="point_to_plane"),
                         gates=GateConfig(max_translation=0.25, max_rotation_deg=4.5))
    frames = [0, 1, 2, 5]  # frames 3 and 4 dropped: the last motion is three one-frame motions
    stamped, counted = Odometry(config, LEARNED), Odometry(config, LEARNED)
    stamped_steps = [stamped.register_frame(scans[i], stamp_s=0.1 * i) for i in frames]
    counted_steps = [counted.register_frame(scans[i]) for i in frames]
    assert all(step.accepted for step in stamped_steps)
    rotation_error, translation_error = transform_errors(stamped.pose, poses[5])
    assert rotation_error < 0.5 and translation_error < 0.02
    assert [step.accepted for step in counted_steps] == [True, True, True, False], \
        "without stamps the prior is one frame's motion, and the jump gate refuses the triple step"
    assert "max_" in counted_steps[3].result.reason
    rewound = Odometry(config, LEARNED)  # a stamp that does not advance (a looping bag) is refused, counted
    rewound_steps = [rewound.register_frame(scans[i], stamp_s=s) for i, s in zip(frames[:3], (5.0, 5.1, 5.1))]
    assert [step.accepted for step in rewound_steps] == [True, True, False]
    assert rewound_steps[2].refused and "does not advance" in rewound_steps[2].reason and rewound.refused_stamps == 1


def test_scale_motion_extrapolates_a_constant_velocity():
    step = make_transform(Rotation.from_euler("z", 3.0, degrees=True).as_matrix(), [0.15, 0.0, 0.0])
    np.testing.assert_allclose(scale_motion(step, 0.0), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(scale_motion(step, 1.0), step, atol=1e-12)
    doubled = scale_motion(step, 2.0)
    assert rotation_angle_deg(doubled[:3, :3]) == pytest.approx(6.0)
    np.testing.assert_allclose(doubled[:3, 3], [0.3, 0.0, 0.0])


# ---- the DBENet descriptor -------------------------------------------------------------------

def test_dbenet_descriptor_with_a_random_network_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = build_model(ModelConfig.indoor())
    weights_path, _ = save_checkpoint(model, tmp_path / "random_indoor")
    config = with_voxel_size(fpfh_config(), 0.1)
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, name="dbenet", model=str(weights_path)))
    small = synthetic_terrain(count=3000)
    features = compute_features(small, config)
    assert features.descriptors.shape == (len(features.keypoints), 32)
    np.testing.assert_allclose(np.linalg.norm(features.descriptors, axis=1), 1.0, atol=1e-4)
    moved_points = transform_points(small, invert_transform(KNOWN_MOTION))
    moved = compute_features(moved_points, config)
    result = register_features(moved, features, config)
    assert result.num_correspondences > 0
    assert _rows_within(result.matched_points()[0], moved.keypoints) and _rows_within(result.matched_points()[1], features.keypoints)
    rotation = result.transformation[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
    assert np.linalg.det(rotation) == pytest.approx(1.0) and np.array_equal(result.transformation[3], [0, 0, 0, 1])
    assert {"matching", "ransac", "total"} <= set(result.timings)

    threads = torch.get_num_threads()
    try:
        single = config.replace(descriptor=dataclasses.replace(config.descriptor, threads=1))
        torch.set_num_threads(2)
        np.testing.assert_allclose(compute_features(small, single).descriptors, features.descriptors, atol=1e-5)
        with pytest.raises(ValueError, match="at least 1"):
            dataclasses.replace(config.descriptor, threads=0)
        fpfh_single = fpfh_config().replace(descriptor=dataclasses.replace(fpfh_config().descriptor, threads=1))
        register(small, moved_points, fpfh_single)
        assert torch.get_num_threads() == 2, "the library leaves torch's process-wide setting to the entry point"
    finally:
        torch.set_num_threads(threads)


def _rows_within(rows: np.ndarray, array: np.ndarray) -> bool:
    """Whether every row of ``rows`` is a row of ``array``."""
    return set(map(tuple, rows.tolist())) <= set(map(tuple, array.tolist()))


@pytest.mark.parametrize("section, values", [("match", {"num_keypoints": 0}), ("match", {"num_keypoints": -5}),
                                             ("descriptor", {"threads": 0}), ("descriptor", {"threads": "2"})])
def test_counts_in_the_configuration_are_none_or_positive(section, values):
    """0 means "all" / "torch's default" only as a node parameter; in the configuration it is an error."""
    with pytest.raises(ValueError, match="at least 1"):
        RegistrationConfig.from_dict({section: values})
