"""The real-data yardstick (`dbenet eval real`): re-posing, the tables it prints, the real pairs it builds."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dbenet_core.cli import main as dbenet
from dbenet_core.datasets.paths import shared_data_folder
from dbenet_core.evaluation import yardstick
from dbenet_core.geometry import motion_magnitude, transform_points

SHARED = shared_data_folder()
needs_shared = pytest.mark.skipif(not (SHARED / "3dmatch").is_dir(), reason=f"real data folder {SHARED} is absent")


def test_indoor_pose_is_any_rotation_about_the_centroid():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(500, 3)) + [3.0, -1.0, 2.0]
    angles = []
    for _ in range(50):
        T = yardstick.random_pose("indoor", source, rng)
        np.testing.assert_allclose(transform_points(source, T).mean(axis=0), source.mean(axis=0), atol=1e-9)
        angles.append(motion_magnitude(T)[0])
    assert max(angles) > 150.0 and min(angles) < 60.0


def test_lidar_pose_is_a_yaw_and_a_horizontal_shift_of_at_most_5_m():
    rng = np.random.default_rng(1)
    shifts = []
    for _ in range(50):
        T = yardstick.random_pose("outdoor", np.zeros((10, 3)), rng)
        np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)
        assert T[2, 3] == 0.0
        shifts.append(np.linalg.norm(T[:2, 3]))
    assert max(shifts) <= yardstick.LIDAR_MAX_SHIFT_M and max(shifts) > 3.0


def _trial(descriptor, pose, success, ratio):
    return yardstick.Trial("kitti", "p", pose, descriptor, success, success, False, ratio, 1.0, 0.1, 0.5)


def test_summary_separates_random_and_unmoved_poses_and_renders_the_ratio():
    trials = [_trial("fpfh", 0, True, 0.2), _trial("fpfh", 1, True, 0.2), _trial("fpfh", 2, False, 0.1),
              _trial("dbenet", 0, True, 0.4), _trial("dbenet", 1, False, 0.1), _trial("dbenet", 2, False, 0.2)]
    summary = yardstick.summarise(trials)
    assert summary["kitti"]["dbenet"]["unmoved"]["success"] == 1.0
    assert summary["kitti"]["dbenet"]["random"]["success"] == 0.0
    assert summary["kitti"]["fpfh"]["random"]["success"] == 0.5
    table = yardstick.render_markdown(summary)
    dbenet_row = next(line for line in table.splitlines() if "| dbenet |" in line)
    assert dbenet_row.endswith("| 0.00x / 1.00x |")


def test_confusion_counts_right_and_wrong_against_accepted_and_rejected_over_every_pose():
    def trial(pose, success, accepted):
        return yardstick.Trial("hilti", "p", pose, "dbenet", accepted, success, False, 0.1, 1.0, 0.1, 0.5)

    trials = [trial(0, True, True), trial(1, True, False), trial(2, True, False), trial(3, False, True), trial(4, False, False)]
    table = yardstick.render_confusion(yardstick.summarise(trials))
    assert "| hilti | dbenet | 1 | 2 | 1 | 1 |" in table


@needs_shared
def test_wide_baseline_pairs_are_held_out_keyframes_5_to_11_m_apart():
    pairs = yardstick.load_pairs(SHARED, ("hilti_wide",))
    assert len(pairs) == 21
    for pair in pairs:
        source, target = map(int, pair.name.split("->"))
        assert source > target and {source, target} <= set(yardstick.HILTI_TEST_FRAMES)
        assert 5.0 <= np.linalg.norm(pair.T_target_source[:3, 3]) <= 11.0


@needs_shared
def test_kinect_fragments_overlap_under_their_ground_truth():
    pairs = yardstick.load_pairs(SHARED, ("kinect",))
    assert len(pairs) == 2
    for pair in pairs:
        tree = cKDTree(pair.target)
        aligned = tree.query(transform_points(pair.source, pair.T_target_source))[0]
        unaligned = tree.query(pair.source)[0]
        assert np.mean(aligned < 0.05) > 0.3 > np.mean(unaligned < 0.05), pair.name


@needs_shared
def test_eval_real_registers_the_kitti_pair_with_fpfh_at_a_random_pose(tmp_path):
    code = dbenet(["eval", "real", "--shared-data", str(SHARED), "--groups", "kitti", "--poses", "1",
                   "--descriptors", "fpfh", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    report = json.loads((tmp_path / "yardstick.json").read_text())
    trials = report["trials"]
    assert [t["pose"] for t in trials] == [0, 1]
    assert all(t["success"] and t["translation_error_m"] < 0.3 for t in trials), trials
    assert "| kitti | fpfh |" in (tmp_path / "yardstick.md").read_text()


@pytest.mark.parametrize("count", ["-1", "two"])
def test_eval_real_refuses_a_pose_count_that_is_not_a_whole_number(count, capsys):
    assert dbenet(["eval", "real", "--poses", count, "--quiet"]) == 2
    assert "--poses" in capsys.readouterr().err


def test_eval_real_without_the_data_folder_is_bad_input(tmp_path, capsys):
    assert dbenet(["eval", "real", "--shared-data", str(tmp_path / "absent"), "--quiet"]) == 2
    assert "absent" in capsys.readouterr().err


@needs_shared
def test_hilti_walk_with_fpfh_accepts_every_scan_and_tracks_the_lio_poses():
    configs = {"fpfh": yardstick.descriptor_configs({}, threads=None)["fpfh"]}
    walk = yardstick.hilti_walk(SHARED, configs)["fpfh"]
    assert walk["scans"] == len(yardstick.HILTI_TEST_FRAMES)
    assert walk["accepted"] == walk["scans"] - 1
    assert walk["ate_m"] < 0.045  # measured 0.015 m (2026-12-17)
