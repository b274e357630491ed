"""Training: losses, training-pair data sets, the trainer (resume, transfer + freeze, DDP) and its CLI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from dbenet_core.datasets.kitti import write_sequence
from dbenet_core.datasets.training_pairs import (
    LIDAR_TILT_DEG,
    AugmentConfig,
    TrainingDataError,
    kitti_dataset,
    positive_pairs,
    threedmatch_dataset,
)
from dbenet_core.geometry import transform_points
from dbenet_core.training.loss import (
    ContrastiveLossConfig,
    LossError,
    distillation_loss,
    hardest_contrastive_loss,
)

RADIUS = 0.0375


def _grid_points(count: int, spacing: float = 0.1) -> torch.Tensor:
    """``count`` points on a grid, ``spacing`` metres apart (farther than RADIUS from each other)."""
    side = int(np.ceil(count ** (1 / 3)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)[:count]
    return torch.tensor(grid * spacing, dtype=torch.float32)


def _one_hot_sample(count: int = 32):
    """Two identical clouds whose descriptors are one-hot (pairwise distance sqrt 2 > m_n = 1.4)."""
    points = _grid_points(count)
    features = torch.eye(32)[:count]
    pairs = torch.stack([torch.arange(count), torch.arange(count)], dim=1)
    return features, points, pairs


def test_loss_is_zero_for_perfect_descriptors_and_positive_for_swapped_ones():
    features, points, pairs = _one_hot_sample()
    positive, negative = hardest_contrastive_loss(features, features.clone(), points, points.clone(), pairs, RADIUS)
    assert float(positive) == 0.0 and float(negative) == 0.0
    swapped = features.roll(1, dims=0)
    positive, negative = hardest_contrastive_loss(features, swapped, points, points.clone(), pairs, RADIUS)
    assert float(positive) > 0.0 and float(negative) > 0.0


def test_loss_ignores_false_negatives_within_the_radius():
    features, points, pairs = _one_hot_sample()
    close = points + torch.tensor([0.01, 0.0, 0.0])
    both_points = torch.cat([points, close])
    both_features = torch.cat([features, features])
    both_pairs = torch.cat([pairs, pairs + len(points)])
    _, negative = hardest_contrastive_loss(both_features, both_features.clone(), both_points, both_points.clone(),
                                           both_pairs, RADIUS)
    assert float(negative) == 0.0
    _, negative_without_exclusion = hardest_contrastive_loss(both_features, both_features.clone(), both_points,
                                                             both_points.clone(), both_pairs, 0.0)
    assert float(negative_without_exclusion) > 0.0


def test_loss_uses_the_configured_sample_counts_and_margins():
    features, points, pairs = _one_hot_sample()
    swapped = features.roll(1, dims=0)
    for margin in (1.0, 2.0):
        # every anchor's descriptor reappears at a point 0.1 m away (outside RADIUS): hardest negative distance 0
        relaxed = ContrastiveLossConfig(num_positives=4, num_negative_candidates=len(points), negative_margin=margin)
        positive, negative = hardest_contrastive_loss(features, swapped, points, points.clone(), pairs, RADIUS, relaxed)
        assert float(positive) == pytest.approx((2 ** 0.5 - 0.1) ** 2, rel=1e-5)
        assert float(negative) == pytest.approx(margin ** 2, rel=1e-6)


def test_loss_rejects_inconsistent_inputs():
    features, points, pairs = _one_hot_sample()
    with pytest.raises(LossError, match="non-empty"):
        hardest_contrastive_loss(features, features, points, points, pairs[:0], RADIUS)
    with pytest.raises(LossError, match="out of range"):
        hardest_contrastive_loss(features, features, points, points, pairs + 100, RADIUS)
    with pytest.raises(LossError, match="points"):
        hardest_contrastive_loss(features, features, points[:5], points, pairs, RADIUS)


def test_distillation_loss_is_zero_for_equal_features_and_grows_with_difference():
    teacher = torch.randn(10, 256)
    assert float(distillation_loss(teacher.clone(), teacher)) == pytest.approx(0.0, abs=1e-7)
    near = float(distillation_loss(teacher + 0.1 * torch.randn(10, 256), teacher))
    far = float(distillation_loss(torch.randn(10, 256), teacher))
    assert 0.0 < near < far
    with pytest.raises(LossError, match="shape"):
        distillation_loss(teacher[:5], teacher)


def _write_fragments(root, scene="room", count=3, seed=0):
    """A tiny 3DMatch training layout: overlapping crops of one random surface set in the world frame."""
    rng = np.random.default_rng(seed)
    world = rng.uniform(0.0, 1.0, size=(4000, 3)).astype(np.float32)
    world[:, 2] = np.round(world[:, 2] * 4) / 4
    names = []
    for index in range(count):
        keep = (world[:, 0] > 0.15 * index) & (world[:, 0] < 0.15 * index + 0.7)
        names.append(f"{scene}@seq-01_{index:03d}.npz")
        np.savez(root / names[-1], pcd=world[keep], color=np.zeros_like(world[keep]))
    lines = [f"{names[i]} {names[i + 1]} 0.5" for i in range(count - 1)]
    (root / f"{scene}-0.30.txt").write_text("\n".join(lines) + "\n")


def test_threedmatch_pairs_carry_the_ground_truth_through_crop_and_rotation(tmp_path):
    _write_fragments(tmp_path)
    dataset = threedmatch_dataset(tmp_path, AugmentConfig.indoor(voxel_size=0.025, crop_voxels=300), seed=3)
    assert len(dataset) == 2
    pair = dataset.sample(1, epoch=2)
    assert len(pair.points0) <= 300 and len(pair.points1) <= 300
    pairs = positive_pairs(pair.points0, pair.points1, pair.T_1_0, 0.0375)
    moved = transform_points(pair.points0, pair.T_1_0)
    assert len(pairs) > 50
    assert np.linalg.norm(moved[pairs[:, 0]] - pair.points1[pairs[:, 1]], axis=1).max() < 0.0375
    again = dataset.sample(1, epoch=2)
    np.testing.assert_array_equal(pair.points0, again.points0)
    other_epoch = dataset.sample(1, epoch=3)
    assert not np.allclose(pair.T_1_0, other_epoch.T_1_0)


def test_outdoor_augmentation_rotates_about_the_vertical_axis_and_tilts_a_few_degrees(tmp_path):
    _write_fragments(tmp_path)
    dataset = threedmatch_dataset(tmp_path, AugmentConfig.outdoor(voxel_size=0.05, crop_voxels=None))
    rotation = dataset.sample(0, epoch=1).T_1_0[:3, :3]
    # each cloud of the pair is tilted by at most LIDAR_TILT_DEG, so their relative tilt is at most twice that
    assert np.degrees(np.arccos(np.clip(rotation[2, 2], -1.0, 1.0))) <= 2 * LIDAR_TILT_DEG + 1e-9
    assert abs(rotation[0, 0]) < 0.9999


def test_threedmatch_layout_errors_name_the_problem(tmp_path):
    with pytest.raises(TrainingDataError, match="no pair lists"):
        threedmatch_dataset(tmp_path, AugmentConfig.indoor())
    (tmp_path / "room-0.30.txt").write_text("missing_a.npz missing_b.npz 0.5\n")
    with pytest.raises(TrainingDataError, match="does not exist"):
        threedmatch_dataset(tmp_path, AugmentConfig.indoor())


def test_kitti_pairs_are_far_enough_apart_and_use_the_pose_ground_truth(tmp_path):
    rng = np.random.default_rng(1)
    world = np.concatenate([rng.uniform([-40, -40, -2], [40, 40, 0], size=(6000, 3)),
                            rng.uniform([-40, 8, -2], [40, 9, 4], size=(3000, 3))]).astype(np.float32)
    poses = np.tile(np.eye(4), (8, 1, 1))
    poses[:, 0, 3] = np.arange(8) * 4.0
    scans = [np.hstack([transform_points(world, np.linalg.inv(pose)), np.zeros((len(world), 1), np.float32)])
             for pose in poses]
    calib = {"Tr": np.eye(4)[:3]}
    write_sequence(tmp_path, "00", scans, np.arange(8) * 0.1, calib, poses_velo=poses)
    dataset = kitti_dataset(tmp_path, AugmentConfig.outdoor(crop_voxels=None), min_distance=10.0)
    names = [record.name for record in dataset.records]
    assert names[0] == "00/000000-000003"
    assert all(np.linalg.norm(record.T_1_0[:3, 3]) >= 10.0 for record in dataset.records)
    pair = dataset.sample(0)
    distance, _ = cKDTree(pair.points1).query(transform_points(pair.points0, pair.T_1_0))
    assert np.median(distance) < 0.3
    with pytest.raises(TrainingDataError, match="at least 100"):
        kitti_dataset(tmp_path, AugmentConfig.outdoor(), min_distance=100.0)


def _train_config(tmp_path, out_name="run", **overrides):
    from dbenet_core.training.train_config import TrainConfig

    root = tmp_path / "data"
    if not root.is_dir():
        root.mkdir()
        _write_fragments(root, count=4)
    options = dict(dataset="threedmatch", root=root, out=tmp_path / out_name, steps=4, variant="fcgf", batch=1,
                   lr=0.05, crop_voxels=250, checkpoint_every=2, threads=1, progress=False)
    options.update(overrides)
    return TrainConfig(**options)


def _fixed_pair_loss(model, pair) -> float:
    from dbenet_core.model import prepare_batch
    from dbenet_core.training.batch_loss import contrastive_terms

    model.eval()
    with torch.no_grad():
        output = model(prepare_batch([pair.points0, pair.points1], model.config))
        positive, negative = contrastive_terms(output, [pair], 1.5 * model.config.voxel_size,
                                               ContrastiveLossConfig(), torch.Generator().manual_seed(0))
    return float(positive + negative)


def test_a_few_training_steps_reduce_the_loss(tmp_path):
    from dbenet_core.model import ModelConfig, build_model
    from dbenet_core.training.trainer import build_datasets, train

    config = _train_config(tmp_path, steps=12, checkpoint_every=12, optimizer="adam", lr=1e-3)
    train_set, _ = build_datasets(config, 0.025)
    pair = train_set.sample(0, 0)
    torch.manual_seed(config.seed)
    before = _fixed_pair_loss(build_model(ModelConfig.indoor("fcgf")), pair)
    result = train(config)
    after = _fixed_pair_loss(result.model, pair)
    assert after < before
    assert (config.out / "metrics.csv").is_file() and (config.out / "curves.png").is_file()


def test_resume_continues_from_the_same_step(tmp_path):
    import json

    from dbenet_core.training.trainer import train

    straight = train(_train_config(tmp_path, "straight", steps=4))
    train(_train_config(tmp_path, "interrupted", steps=2))
    resumed = train(_train_config(tmp_path, "interrupted", steps=4, resume=True))
    for key, tensor in straight.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], tensor, rtol=0, atol=1e-6, msg=key)
    losses = [json.loads((tmp_path / name / "metrics.json").read_text())["steps"] for name in ("straight", "interrupted")]
    assert [row["step"] for row in losses[1]] == [1, 2, 3, 4]
    assert [row["loss"] for row in losses[1]] == pytest.approx([row["loss"] for row in losses[0]], abs=1e-6)


def test_init_transfer_and_freeze_keep_frozen_weights_unchanged(tmp_path):
    from dbenet_core.model import ModelConfig, build_model
    from dbenet_core.training.recipes import export_me_checkpoint
    from dbenet_core.training.trainer import train

    source = build_model(ModelConfig.indoor("fcgf"))
    transfer = export_me_checkpoint(source, tmp_path / "stage1_me.pth")
    config = _train_config(tmp_path, variant="dbenet", steps=2, init=transfer, init_kind="imfnet",
                           freeze="encoder+decoder", crop_voxels=150)
    result = train(config)
    trained = result.model.state_dict()
    for key, tensor in source.state_dict().items():
        torch.testing.assert_close(trained[key], tensor, rtol=0, atol=0, msg=key)
    initial = build_model(ModelConfig.indoor("dbenet")).state_dict()
    changed = [key for key in trained if key.startswith(("kpfcn.", "attention_fusion."))
               and trained[key].is_floating_point() and not torch.equal(trained[key], initial[key])]
    assert changed
    assert result.import_report["loaded"] == len(source.state_dict())
    assert result.import_report["mismatched"] == 0


def test_training_options_are_checked(tmp_path):
    from dbenet_core.training.train_config import TrainingError
    from dbenet_core.training.trainer import train

    with pytest.raises(TrainingError, match="--freeze needs --init"):
        train(_train_config(tmp_path, freeze="encoder"))
    with pytest.raises(TrainingError, match="unknown freeze"):
        train(_train_config(tmp_path, freeze="everything"))
    with pytest.raises(TrainingError, match="no training_state"):
        train(_train_config(tmp_path, "empty", resume=True))


def _ddp_worker(rank: int, world_size: int, port: int, config, results) -> None:
    import os

    from dbenet_core.training.trainer import train

    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world_size),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    result = train(config)
    torch.save({k: v for k, v in result.model.named_parameters()}, results / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_ddp_two_processes_keep_replicas_identical(tmp_path):
    import json
    import socket

    import torch.multiprocessing as mp

    from dbenet_core.training.distributed import ProcessInfo, batch_indices

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = _train_config(tmp_path, steps=2)
    mp.spawn(_ddp_worker, args=(2, port, config, tmp_path), nprocs=2, join=True)
    rank0, rank1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    for key in rank0:
        torch.testing.assert_close(rank0[key], rank1[key], rtol=0, atol=1e-7, msg=key)
    shards = [batch_indices(0, 3, 1, ProcessInfo(rank, 2), config.seed)[1] for rank in (0, 1)]
    assert set(shards[0]).isdisjoint(shards[1])
    summary = json.loads((config.out / "metrics.json").read_text())["summary"]
    assert summary["world_size"] == 2


def test_two_stage_recipe_ships_fp16_dbenet_weights_carrying_the_stage1_sfcn(tmp_path):
    import json

    from dbenet_core.checkpoints import load_model
    from dbenet_core.training.provenance import fingerprint
    from dbenet_core.training.recipes import RecipeConfig, run_two_stage

    training = _train_config(tmp_path, steps=1, crop_voxels=150, checkpoint_every=1)
    recipe = RecipeConfig(training=training, out=tmp_path / "recipe", stage1_steps=1, stage2_steps=1,
                          ship=tmp_path / "weights")
    result = run_two_stage(recipe)
    weights, metadata = result.shipped
    assert json.loads(metadata.read_text())["dtype"] == "float16"
    text = metadata.read_text()
    assert str(tmp_path) not in text and "/tmp" not in text, "the shipped JSON names data by hash, not by path"
    data = json.loads(text)["provenance"]["training"]["root"]
    assert data == fingerprint(training.root) and data["files"] > 0 and len(data["sha256"]) == 64
    shipped = load_model(weights)
    assert shipped.config.variant == "dbenet"
    stage1 = result.stage1.model.state_dict()
    shipped_state = shipped.state_dict()
    for key in ("conv1.weight", "block4.conv2.weight", "final.weight", "final.bias"):
        torch.testing.assert_close(shipped_state[key], stage1[key].half().float(), rtol=0, atol=0)


def test_model_report_registers_the_real_redkitchen_pair_with_fpfh(shared_data):
    from dbenet_core.training.model_report import evaluate_pair, real_pairs, summarise

    name, source, target, truth = [pair for pair in real_pairs("indoor", shared_data) if "redkitchen" in pair[0]][0]
    evaluation = evaluate_pair(name, source, target, truth, "indoor", "fpfh", "indoor")
    assert evaluation.success and evaluation.matched
    # measured 2.76 deg / 5.7 cm (2026-12-17, after e455d05; 1.04 deg / 1.8 cm before); the limits are 2x
    assert evaluation.rotation_error_deg < 6.0 and evaluation.translation_error_m < 0.12
    assert summarise([evaluation])["real/fpfh"]["success"] == 1.0


def test_distillation_from_a_teacher_checkpoint_enters_the_loss(tmp_path):
    import json

    from dbenet_core.checkpoints import save_checkpoint
    from dbenet_core.model import ModelConfig, build_model
    from dbenet_core.training.trainer import train

    teacher, _ = save_checkpoint(build_model(ModelConfig.indoor("dbenet")), tmp_path / "teacher")
    train(_train_config(tmp_path, variant="dbenet", steps=1, crop_voxels=150, kd_teacher=teacher, kd_weight=2.0))
    row = json.loads((tmp_path / "run" / "metrics.json").read_text())["steps"][0]
    assert row["distillation"] > 0.0
    assert row["loss"] == pytest.approx(row["positive"] + row["negative"] + 2.0 * row["distillation"], rel=1e-5)


def test_cli_reports_bad_input_with_exit_code_2(tmp_path, capsys):
    import argparse

    from dbenet_core.training.cli import add_arguments, main

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--dataset", "threedmatch", "--root", str(tmp_path / "absent"), "--out",
                              str(tmp_path / "run"), "--steps", "1", "--no-progress"])
    assert main(args) == 2
    assert "no pair lists" in capsys.readouterr().err


def test_a_model_with_an_fpfh_weight_trains_on_the_descriptor_registration_computes(tmp_path):
    import json

    from dbenet_core.descriptors import dbenet_features
    from dbenet_core.model import prepare_batch
    from dbenet_core.presets import preset
    from dbenet_core.training.fused_descriptors import fpfh_settings, training_descriptors
    from dbenet_core.training.train_config import TrainingError
    from dbenet_core.training.trainer import build_datasets, train

    result = train(_train_config(tmp_path, steps=2, fpfh_weight=0.5, fused_loss=True, val_root=tmp_path / "data",
                                 val_pairs=1))
    assert json.loads(result.model_path.with_suffix(".json").read_text())["config"]["fpfh_weight"] == 0.5
    pair = build_datasets(_train_config(tmp_path), 0.025)[0].sample(1, 3)
    model = result.model.eval()
    batch = prepare_batch([pair.points0], model.config)
    with torch.no_grad():
        output = model(batch)
    seen = training_descriptors(output, batch, [pair.viewpoint0], model.config, fpfh_settings("indoor", model.config))
    config = preset("indoor")
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, model=str(result.model_path)))
    keypoints, registered = dbenet_features(pair.points0, config, pair.viewpoint0)
    np.testing.assert_allclose(keypoints, batch.centroids, atol=1e-6)
    assert registered.shape == tuple(seen.features.shape) == (len(keypoints), 65)
    np.testing.assert_allclose(registered, seen.features.numpy(), atol=1e-5)
    with pytest.raises(TrainingError, match="fpfh-weight"):
        train(_train_config(tmp_path, "bad", fpfh_weight=1.0))
    with pytest.raises(TrainingError, match="fused-loss needs"):
        train(_train_config(tmp_path, "unweighted", fused_loss=True))


def test_augmentation_moves_the_sensor_position_with_the_cloud(tmp_path):
    from dbenet_core.training.trainer import build_datasets

    train_set, _ = build_datasets(_train_config(tmp_path), 0.025)
    pair = train_set.sample(0, 5)
    raw = train_set._cloud(train_set.records[0].source0)
    ranges = np.linalg.norm(pair.points0 - pair.viewpoint0, axis=1)
    gap, _ = cKDTree(np.linalg.norm(raw, axis=1)[:, None]).query(ranges[:, None])
    assert gap.max() < 1e-4, "every augmented point keeps its distance to the sensor"
    assert np.linalg.norm(pair.viewpoint0) > 0.01, "the rotation about the centroid moved the sensor"
