"""The learned FPFH head (rotation-invariant part of the dbenet descriptor), its training, and the
estimated viewpoint that keeps normals consistent when a fragment is re-posed."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dbenet_core.checkpoints import CheckpointError, load_model, save_checkpoint
from dbenet_core.cli import main as cli_main
from dbenet_core.config import ConfigError, DescriptorConfig
from dbenet_core.features import compute_features
from dbenet_core.fpfh import multiscale_fpfh
from dbenet_core.geometry import transform_points
from dbenet_core.model import ModelConfig, build_model
from dbenet_core.model.config import ModelConfigError
from dbenet_core.model.fpfh_head import describe_histograms
from dbenet_core.pointcloud import estimate_normals, estimate_viewpoint, voxel_downsample
from dbenet_core.presets import indoor
from dbenet_core.training.train_head import HeadTrainingConfig, build_pairs, control_descriptors, nearest_inlier_ratio, train_head

HEAD = {"fpfh_head_radius_factors": [5.0, 10.0], "fpfh_head_max_nn": [100, 100], "fpfh_head_hidden": 16,
        "fpfh_head_channels": 8}


def room_interior(seed: int = 0, count: int = 20000) -> np.ndarray:
    """Points on the floor and three walls of a 4 x 3 x 2.5 m room with a box in it (metres)."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(size=(2, count))
    face = rng.integers(0, 5, count)
    points = np.zeros((count, 3))
    points[face == 0] = np.c_[4 * u, 3 * v, np.zeros(count)][face == 0]              # floor
    points[face == 1] = np.c_[4 * u, np.zeros(count), 2.5 * v][face == 1]            # wall y = 0
    points[face == 2] = np.c_[np.zeros(count), 3 * u, 2.5 * v][face == 2]            # wall x = 0
    points[face == 3] = np.c_[4 * u, np.full(count, 3.0), 2.5 * v][face == 3]        # wall y = 3
    points[face == 4] = np.c_[1 + 0.6 * u, 1 + 0.6 * v, np.full(count, 0.7)][face == 4]  # box top
    return points


def camera_agreement(points: np.ndarray, viewpoint: np.ndarray, camera: np.ndarray) -> float:
    """Share of points whose normals oriented towards ``viewpoint`` equal those towards ``camera``."""
    cloud = voxel_downsample(points, 0.05)
    estimate_normals(cloud, 0.1, 30, camera)
    towards_camera = np.asarray(cloud.normals).copy()
    estimate_normals(cloud, 0.1, 30, viewpoint)
    return float(np.mean(np.sum(towards_camera * np.asarray(cloud.normals), axis=1) > 0))


def test_the_estimated_viewpoint_orients_normals_as_the_camera_does_after_a_re_posing():
    points, camera = room_interior(), np.array([3.0, 1.5, 1.4])  # inside the room, facing the walls
    for seed in range(3):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
        T[:3, 3] = [5.0, -2.0, 1.0]
        moved, moved_camera = transform_points(points, T), transform_points(camera[None], T)[0]
        estimate = estimate_viewpoint(moved, 0.05, seed=0)
        assert camera_agreement(moved, estimate, moved_camera) > 0.95
    assert camera_agreement(moved, np.zeros(3), moved_camera) < 0.8  # the frame origin is no camera any more


def test_the_indoor_preset_estimates_the_viewpoint_and_the_setting_is_validated():
    assert indoor().descriptor.viewpoint == "estimate"
    assert DescriptorConfig().viewpoint == "origin"
    with pytest.raises(ConfigError, match="descriptor.viewpoint"):
        DescriptorConfig(viewpoint="camera")


def test_multiscale_fpfh_is_pose_invariant_at_the_base_radius_and_close_above_it():
    points = room_interior(count=30000)
    keypoints = np.asarray(voxel_downsample(points, 0.05).points)
    camera = np.array([3.0, 1.5, 1.4])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [40, -70, 120], degrees=True).as_matrix()
    plain = multiscale_fpfh(keypoints, 0.05, [5.0, 10.0], [100, 100], camera)
    moved = multiscale_fpfh(transform_points(keypoints, T), 0.05, [5.0, 10.0], [100, 100], transform_points(camera[None], T)[0])
    assert plain.shape == (len(keypoints), 66)
    difference = np.abs(moved[:, :33] - plain[:, :33])  # histogram bins in [0, 100]
    assert np.mean(difference < 1e-2) > 0.99 and difference.max() < 5.0  # neighbours on the radius may flip
    # the 10-voxel block is read from a support cloud subsampled in the moved frame: close, not equal
    similarity = np.sum(control_descriptors(moved[:, 33:]) * control_descriptors(plain[:, 33:]), axis=1)
    assert np.median(similarity) > 0.95


def test_model_head_configuration_is_validated():
    with pytest.raises(ModelConfigError, match="differ in length"):
        ModelConfig(fpfh_head_radius_factors=[5.0], fpfh_head_max_nn=[])
    with pytest.raises(ModelConfigError, match=r"fpfh_head_radius_factors must be a number in \(0, 100\]"):
        ModelConfig(fpfh_head_radius_factors=[-5.0], fpfh_head_max_nn=[100])
    assert not ModelConfig().has_fpfh_head and build_model(ModelConfig()).fpfh_head is None


def test_a_model_with_a_head_round_trips_and_a_head_without_weights_is_refused(tmp_path):
    torch.manual_seed(0)
    model = build_model(dataclasses.replace(ModelConfig.indoor(), fpfh_weight=0.9, **HEAD))
    weights_path, json_path = save_checkpoint(model, tmp_path / "with_head")
    loaded = load_model(weights_path)
    assert loaded.config.fpfh_head_radius_factors == [5.0, 10.0]
    for key, tensor in model.fpfh_head.state_dict().items():
        torch.testing.assert_close(loaded.fpfh_head.state_dict()[key], tensor)
    plain_path, plain_json = save_checkpoint(build_model(ModelConfig.indoor()), tmp_path / "without_head")
    meta = json.loads(plain_json.read_text())
    meta["config"].update(HEAD)
    plain_json.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="missing.*fpfh_head"):
        load_model(plain_path)


def test_the_dbenet_descriptor_of_a_model_with_a_head_is_the_weighted_head_and_network(tmp_path):
    torch.manual_seed(0)
    model = build_model(dataclasses.replace(ModelConfig.indoor(), fpfh_weight=0.8, **HEAD))
    weights_path, _ = save_checkpoint(model, tmp_path / "head")
    cloud = room_interior(count=15000) * 0.5  # about 2 x 1.5 m: a fragment-sized cloud at 0.025 m voxels
    config = indoor()
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, model=str(weights_path), rescale=True),
                            voxel=dataclasses.replace(config.voxel, voxel_size=0.05))
    features = compute_features(cloud, config)
    network = compute_features(cloud, config.replace(descriptor=dataclasses.replace(config.descriptor, fpfh_weight=0.0)))
    assert features.descriptors.shape[1] == 8 + 32
    np.testing.assert_allclose(np.linalg.norm(features.descriptors, axis=1), 1.0, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(features.descriptors[:, :8], axis=1), 0.8, atol=1e-4)
    np.testing.assert_allclose(features.descriptors[:, 8:], 0.6 * network.descriptors, atol=1e-5)


@pytest.fixture(scope="module")
def tiny_rooms(tmp_path_factory):
    """Two small synthetic rooms in the FCGF 3DMatch training layout (voxel fusion, coarse camera)."""
    root = tmp_path_factory.mktemp("rooms")
    assert cli_main(["synth", "indoor", "--out", str(root), "--scenes", "2", "--fragments", "4", "--frames", "3",
                       "--stride", "8", "--fusion", "voxel", "--yaw-per-fragment", "10"]) == 0
    return root


def test_head_training_beats_its_untrained_start_on_held_out_pairs(tiny_rooms, tmp_path):
    from dbenet_core.datasets.training_pairs import load_npz_points, threedmatch_records
    from dbenet_core.model.fpfh_head import FpfhHead

    config = HeadTrainingConfig(radius_factors=[5.0, 10.0], max_nn=[100, 100], hidden=32, channels=16, steps=150,
                                correspondences=128, val_fraction=0.25, val_every=50)
    records = threedmatch_records(tiny_rooms)
    pairs = build_pairs(records, load_npz_points, tmp_path / "cache", 0.05, config, progress=False)
    assert len(pairs) >= 4
    fragments = {record.source0 for record in records} | {record.source1 for record in records}
    arrays = {id(array) for pair in pairs for array in (pair.histograms0, pair.histograms1)}
    assert len(arrays) <= len(fragments) < 2 * len(pairs), "a fragment's rows are held once, whatever its pairs"
    assert pairs[0].histograms0.dtype == np.float16
    again = build_pairs(records, load_npz_points, tmp_path / "cache", 0.05, config, progress=False)
    assert np.array_equal(again[0].histograms0, pairs[0].histograms0), "cached rows equal the computed ones"
    head, rows = train_head(pairs, 0.05, config, progress=False)
    assert [row["step"] for row in rows] == [50, 100, 150]
    assert rows[-1]["val_loss"] < rows[0]["val_loss"]
    held_out = pairs[-1]
    placed = np.full((len(held_out.histograms0), 3), np.inf, dtype=np.float32)
    placed[held_out.positives[:, 0]] = held_out.points1[held_out.positives[:, 1]]
    torch.manual_seed(config.seed)
    untrained = FpfhHead(2, 32, 16).eval()
    trained_ratio = nearest_inlier_ratio(describe_histograms(head, held_out.histograms0),
                                         describe_histograms(head, held_out.histograms1), held_out, 0.05, placed)
    untrained_ratio = nearest_inlier_ratio(describe_histograms(untrained, held_out.histograms0),
                                           describe_histograms(untrained, held_out.histograms1), held_out, 0.05, placed)
    assert trained_ratio > untrained_ratio


def test_train_head_command_writes_the_model_with_its_head_and_refuses_bad_input(tiny_rooms, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli_main(["train-head", "--root", str(tiny_rooms), "--out", str(out), "--steps", "20",
                     "--fpfh-weight", "0.9", "--no-progress"]) == 0
    assert "held-out inlier ratio" in capsys.readouterr().out
    model = load_model(out / "model.safetensors")
    assert model.config.has_fpfh_head and model.config.fpfh_weight == 0.9
    assert (out / "head_curves.png").stat().st_size > 0 and (out / "head_metrics.csv").read_text().startswith("step,")
    assert "fpfh_head" in json.loads((out / "model.json").read_text())["provenance"]
    assert cli_main(["train-head", "--root", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "no pair lists" in capsys.readouterr().err
    assert cli_main(["train-head", "--root", str(tiny_rooms), "--out", str(out), "--fpfh-weight", "1.0"]) == 2
    assert "--fpfh-weight" in capsys.readouterr().err
    assert cli_main(["train-head", "--root", str(tiny_rooms), "--out", str(out), "--hidden", "0"]) == 2
    assert "fpfh_head_hidden must be an integer in [1, 4096], got 0" in capsys.readouterr().err


def test_a_model_with_a_head_describes_sparse_and_flat_clouds_without_failing(tmp_path):
    from dbenet_core.features import RegistrationError

    torch.manual_seed(0)
    weights_path, _ = save_checkpoint(build_model(dataclasses.replace(ModelConfig.indoor(), fpfh_weight=0.9, **HEAD)),
                                      tmp_path / "head")
    config = indoor()
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, model=str(weights_path)))
    rng = np.random.default_rng(0)
    flat = np.c_[rng.uniform(0, 1, (3000, 2)), np.zeros(3000)]  # a plane: no FPFH structure, degenerate viewpoint
    sparse = rng.uniform(0, 5, (40, 3))  # points without neighbours inside the FPFH radii: zero histograms
    for cloud in (flat, sparse):
        features = compute_features(cloud, config)
        assert np.isfinite(features.descriptors).all() and len(features.descriptors) == len(features.keypoints)
    with pytest.raises(RegistrationError, match="keypoints"):
        compute_features(np.zeros((2, 3)), config)


def test_train_head_reads_kitti_scans_and_describes_them_from_the_sensor(tmp_path, capsys):
    from dbenet_core.synthetic import generate_drive, write_kitti_sequence

    drive = generate_drive(num_scans=8, seed=3, azimuth_resolution_deg=0.8)
    write_kitti_sequence(drive, tmp_path / "drive", "00")
    out = tmp_path / "run"
    assert cli_main(["train-head", "--dataset", "kitti", "--root", str(tmp_path / "drive"), "--model", "outdoor",
                     "--min-distance", "2", "--out", str(out), "--steps", "10", "--hidden", "8", "--channels", "4",
                     "--no-progress"]) == 0
    model = load_model(out / "model.safetensors")
    assert model.config.has_fpfh_head and model.config.voxel_size == 0.3
    assert (model.config.fpfh_head_hidden, model.config.fpfh_head_channels) == (8, 4)
    assert model.config.fpfh_weight == load_model("outdoor").config.fpfh_weight  # kept when not given
    training = json.loads((out / "model.json").read_text())["provenance"]["fpfh_head"]["training"]
    assert training["viewpoint"] == "origin"
    capsys.readouterr()


def test_train_head_refuses_a_damaged_fragment_with_its_name(tmp_path, capsys):
    root = tmp_path / "root"
    root.mkdir()
    (root / "a.npz").write_bytes(b"not an npz archive")
    np.savez(root / "b.npz", pcd=room_interior(count=500))
    (root / "room-0.30.txt").write_text("a.npz b.npz 0.5\n")
    assert cli_main(["train-head", "--root", str(root), "--out", str(tmp_path / "run"), "--steps", "5", "--no-progress"]) == 2
    error = capsys.readouterr().err
    assert "cannot read fragment" in error and "a.npz" in error
