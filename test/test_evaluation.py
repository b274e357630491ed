"""Benchmark runners end to end on small data sets built from the real shared clouds."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dbenet_core.cli import main
from dbenet_core.datasets.kitti import write_sequence
from dbenet_core.datasets.threedmatch import GroundTruthPair, ThreeDMatchTest, write_ground_truth
from dbenet_core.estimation import point_to_point_information
from dbenet_core.evaluation.benchmarks import evaluate_3dmatch, evaluate_kitti, kitti_pairs
from dbenet_core.evaluation.metrics import inlier_ratio
from dbenet_core.features import compute_features
from dbenet_core.geometry import transform_points
from dbenet_core.io import read_points, read_transform, write_points
from dbenet_core.matching import correspondences
from dbenet_core.presets import indoor, outdoor


@pytest.fixture
def threedmatch_root(shared_data, tmp_path):
    """The standard test layout with two scenes: the real redkitchen pair 0-5 (official gt.log /
    gt.info entries) and the GeoTransformer demo pair as fragments 0 (ref) and 2 (src), whose
    information matrix is computed from its overlap (points within 3.75 cm under GT)."""
    real = shared_data / "3dmatch"
    root = tmp_path / "threedmatch"
    kitchen = root / "fragments" / "7-scenes-redkitchen"
    write_points(kitchen / "cloud_bin_0.ply", np.load(real / "redkitchen_0_5" / "cloud_bin_0.npy"))
    np.save(kitchen / "cloud_bin_5.npy", np.load(real / "redkitchen_0_5" / "cloud_bin_5.npy"))
    official = ThreeDMatchTest(real, "3DMatch").pairs("7-scenes-redkitchen")
    write_ground_truth(root / "benchmarks" / "3DMatch" / "7-scenes-redkitchen", [p for p in official if (p.i, p.j) == (0, 5)])

    demo = root / "fragments" / "geotransformer-demo"
    demo.mkdir(parents=True)
    reference, source = np.load(real / "geotransformer_demo" / "ref.npy"), np.load(real / "geotransformer_demo" / "src.npy")
    truth = np.load(real / "geotransformer_demo" / "gt.npy")
    np.save(demo / "cloud_bin_0.npy", reference)
    np.save(demo / "cloud_bin_2.npy", source)
    distances, _ = cKDTree(transform_points(source, truth)).query(reference)
    information = point_to_point_information(reference[distances < 0.0375])
    write_ground_truth(root / "benchmarks" / "3DMatch" / "geotransformer-demo", [GroundTruthPair("geotransformer-demo", 0, 2, 3, truth, information)])
    return root


def test_eval_3dmatch_end_to_end(threedmatch_root, tmp_path, capsys):
    out = tmp_path / "report"
    code = main(["eval", "3dmatch", "--root", str(threedmatch_root), "--benchmark", "3DMatch", "--keypoints", "5000",
                 "--descriptor", "fpfh", "--out", str(out), "--quiet"])
    markdown = capsys.readouterr().out
    assert code == 0
    report = json.loads((out / "3dmatch_evaluation.json").read_text())
    assert [row["scene"] for row in report["rows"]] == ["7-scenes-redkitchen", "geotransformer-demo"]
    assert report["summary"]["pairs"] == 2
    assert report["summary"]["RR"] == 1.0 and report["summary"]["FMR"] == 1.0
    assert all(0.05 < row["IR"] <= 1.0 for row in report["rows"])
    assert report["protocol"]["keypoints"] == 5000 and report["config"]["match"]["num_keypoints"] == 5000
    assert "| scene | pairs | FMR | IR | RR |" in markdown and markdown == (out / "3dmatch_evaluation.md").read_text() + "\n"


def test_inlier_ratio_uses_one_way_matches_whatever_the_registration_matching(threedmatch_root):
    config = indoor()
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, name="fpfh"),
                            match=dataclasses.replace(config.match, mutual=True, num_keypoints=2000))
    report = evaluate_3dmatch(threedmatch_root, config, scenes=["7-scenes-redkitchen"], progress=False)
    kitchen = threedmatch_root / "fragments" / "7-scenes-redkitchen"
    target = compute_features(read_points(kitchen / "cloud_bin_0.ply"), config)
    source = compute_features(read_points(kitchen / "cloud_bin_5.npy"), config)
    truth = ThreeDMatchTest(threedmatch_root, "3DMatch").pairs("7-scenes-redkitchen")[0].transformation
    ratios = {}
    for mutual in (False, True):
        match = dataclasses.replace(config.match, num_keypoints=2000, mutual=mutual)
        source_indices, target_indices = correspondences(source.descriptors, target.descriptors, match)
        ratios[mutual] = inlier_ratio(source.keypoints[source_indices], target.keypoints[target_indices], truth)
    assert len(source_indices) < min(2000, len(source.keypoints))
    assert report.rows[0]["IR"] == pytest.approx(ratios[False]) and ratios[False] != pytest.approx(ratios[True])
    assert "one-way" in report.protocol["FMR / IR"] and report.protocol["matching for registration"] == "mutual filter on"


def test_kitti_pairs_are_at_least_the_distance_apart():
    positions = np.column_stack([np.arange(25.0), np.zeros(25), np.zeros(25)])
    assert kitti_pairs(positions, 10.0) == [(0, 10), (11, 21)]
    assert kitti_pairs(positions[:5], 10.0) == []


def test_evaluate_kitti_on_a_sequence_of_the_real_scans(shared_data, tmp_path):
    real = shared_data / "kitti" / "seq00_000000_000001"
    calibration = {"Tr": np.loadtxt(real / "calib_Tr_velo_to_cam.txt", usecols=range(1, 13)).reshape(3, 4)}
    poses = np.stack([np.eye(4), read_transform(real / "T_velo1_to_velo0_icp.txt")])
    scans = [np.fromfile(real / name, dtype=np.float32).reshape(-1, 4) for name in ("000000.bin", "000001.bin")]
    write_sequence(tmp_path, "08", scans, np.array([0.0, 0.1]), calibration, poses)
    config = outdoor()
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, name="fpfh"),
                            voxel=dataclasses.replace(config.voxel, max_range=40.0))
    report = evaluate_kitti(tmp_path, ["08"], config, min_distance=0.5, progress=False)
    assert report.summary["pairs"] == 1 and report.summary["success"] == 1.0
    # measured RTE 0.33 cm, RRE 0.030 deg against the ICP reference (2026-12-17); the limits are 3x
    assert report.summary["RTE_cm"] < 1.0 and report.summary["RRE_deg"] < 0.09


def test_eval_kitti_without_sequences_exits_2(tmp_path, capsys):
    assert main(["eval", "kitti", "--root", str(tmp_path), "--sequences", "8", "--descriptor", "fpfh", "--quiet"]) == 2
    assert "sequences/08" in capsys.readouterr().err


def test_eval_pairs_from_a_list(shared_data, tmp_path, capsys):
    pair = shared_data / "3dmatch" / "redkitchen_0_5"
    listing = tmp_path / "pairs.txt"
    listing.write_text(f"# source target ground truth\n{pair / 'cloud_bin_5.npy'} {pair / 'cloud_bin_0.npy'} {pair / 'gt_T_5_to_0.txt'}\n")
    assert main(["eval", "pairs", str(listing), "--descriptor", "fpfh", "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["summary"]["success"] == 1.0 and report["rows"][0]["rotation_error_deg"] < 3.0  # measured 1.04 deg
    assert report["rows"][0]["preset"].startswith("indoor (auto: extent"), "the default --preset auto, per pair"
    listing.write_text("only-one-field\n")
    assert main(["eval", "pairs", str(listing), "--descriptor", "fpfh", "--quiet"]) == 2
    assert "expected 'SOURCE TARGET GROUND_TRUTH'" in capsys.readouterr().err
