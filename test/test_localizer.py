"""Localisation in a prior map (:class:`dbenet_core.localization.Localizer`): a synthetic street
mapped from its ground-truth poses (``build_map`` over a real rosbag2), then a second pass through
it 1.5 m to the left and 2.5 m ahead localised from an unknown pose; a kidnap, a scan from another
street and bad input. The real Hilti walk: a map without every fifth scan, those scans localised.
FPFH on the synthetic street (fast, no network); the shipped outdoor model on the real walk. Deterministic."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from bag_helpers import write_clouds_bag
from dbenet_core.config import ConfigError
from dbenet_core.errors import InputError
from dbenet_core.features import RegistrationError
from dbenet_core.geometry import make_transform, transform_errors
from dbenet_core.localization import LocalizeConfig, Localizer, MapError, build_map, describe_submaps, read_map, write_map
from dbenet_core.presets import preset
from dbenet_core.trajectory import Trajectory
from dbenet_ros.localize_replay import replay_localize
from dbenet_ros.replay import main as replay_main
from street_map import LAYOUT, build_street, fpfh_outdoor, other_street, second_pass

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SCANS = 24  # at 2 Hz and 10 m/s: a street of about 110 m
FIX_LIMITS = (0.3, 2.0)  # m, deg: the target for a first fix


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """(drive, prior map, described map): the first pass mapped at 0.1 m from its true poses."""
    return build_street(tmp_path_factory.mktemp("street"), SCANS)


def localizer(street, **settings) -> Localizer:
    _, prior_map, described = street
    return Localizer(prior_map, described, fpfh_outdoor(), LocalizeConfig(**settings))


def errors(step, truth) -> tuple[float, float]:
    """(rotation error deg, translation error m) of a step's pose."""
    return transform_errors(step.pose, truth)


def test_the_first_fix_from_an_unknown_pose_is_right_and_tracking_holds(street) -> None:
    drive = street[0]
    loc = localizer(street, check_every=5)
    steps = []
    for k, (scan, truth) in enumerate(second_pass(drive, range(2, 14))):
        steps.append((loc.step(scan, 100.0 + 0.5 * k), truth))
    first, truth = steps[0]
    assert first.state == "localised" and first.estimator == "global", first.reason
    rotation, translation = errors(first, truth)
    assert translation <= FIX_LIMITS[0] and rotation <= FIX_LIMITS[1]
    assert np.all(np.linalg.eigvalsh(first.covariance) > 0) and np.diag(first.covariance)[:3].min() >= 0.3**2 - 1e-12
    for step, truth in steps[1:]:
        assert step.state == "localised" and step.estimator == "tracking", step.reason
        rotation, translation = errors(step, truth)
        assert translation <= 0.2 and rotation <= 1.0
    assert any(note.startswith("check agreed") for step, _ in steps for note in step.notes)


def test_an_initial_pose_is_tracked_from_and_a_wrong_one_is_not_believed(street) -> None:
    drive = street[0]
    (scan, truth), (later, later_truth) = second_pass(drive, [4, 5])
    loc = localizer(street)
    near = loc.step(scan, 100.0, initial_pose=truth @ make_transform(np.eye(3), [0.5, -0.3, 0.0]))
    assert near.estimator == "tracking" and "tracked from the initial pose" in near.notes
    rotation, translation = errors(near, truth)
    assert translation <= 0.2 and rotation <= 1.0
    far = loc.step(later, 100.5, initial_pose=drive.poses[18])  # 60 m away, on the map
    assert far.pose is None or far.estimator == "global", far.notes
    if far.accepted:
        rotation, translation = errors(far, later_truth)
        assert translation <= FIX_LIMITS[0] and rotation <= FIX_LIMITS[1]
    else:
        assert far.state == "lost"


def test_a_kidnap_is_relocalised_within_three_scans_and_no_wrong_pose_is_published(street) -> None:
    """Carried 60 m along the street between two scans: tracking refuses the scan (a jump from the
    prior, or GICP laying it on the old place with too few of its points near the map) and the
    global search relocalises within 3 scans (here on the first: the place search ranks the
    submaps around the new place first). A kidnap to scans 8-10 is not relocalised with FPFH (too
    few inliers against the right submaps: docs/LOCALIZATION.md); no wrong pose either way."""
    drive = street[0]
    loc = localizer(street)
    before, after = second_pass(drive, range(2, 5)), second_pass(drive, range(16, 19))
    steps = [(loc.step(scan, 100.0 + 0.5 * k), truth) for k, (scan, truth) in enumerate(before + after)]
    assert all(step.accepted for step, _ in steps[:3])
    assert any(note.startswith("lost: tracking failed") for note in steps[3][0].notes) or steps[3][0].estimator == "global"
    assert any(step.estimator == "global" for step, _ in steps[3:6]), [step.reason for step, _ in steps[3:]]
    for step, truth in steps:
        if step.accepted:
            rotation, translation = errors(step, truth)
            assert translation <= FIX_LIMITS[0] and rotation <= FIX_LIMITS[1], step.notes
        else:
            assert step.state == "lost" and step.covariance is None and step.reason


def test_a_place_repeated_elsewhere_in_the_map_is_refused_as_ambiguous(tmp_path, street) -> None:
    """The street and an identical copy of it 500 m away in one map: the scan registers against one
    copy, and the place search's alignment with the other, aligned by GICP, overlaps the map as
    much: the fix is refused (no registration against the other copy is needed to see it)."""
    from dbenet_core.io_pcd import write_pcd
    from dbenet_core.trajectory import write_tum

    drive, prior_map, _ = street
    folder = tmp_path / "twin"
    folder.mkdir()
    shift = make_transform(np.eye(3), [500.0, 0.0, 0.0])
    write_pcd(folder / "map.pcd", np.vstack([prior_map.points, prior_map.points + shift[:3, 3]]))
    trajectory = prior_map.trajectory
    write_tum(folder / "trajectory_tum.txt", Trajectory(
        np.concatenate([trajectory.stamps_ns, trajectory.stamps_ns + 10**12]),
        np.concatenate([trajectory.poses, shift @ trajectory.poses])))
    shutil.copy(prior_map.path.parent / "map.json", folder / "map.json")
    twin = read_map(folder)
    described = describe_submaps(twin, fpfh_outdoor(), layout=LAYOUT)
    scan, _ = second_pass(drive, [12])[0]
    step = Localizer(twin, described, fpfh_outdoor()).step(scan, 100.0)
    assert step.pose is None and step.state == "searching", step.notes
    assert step.reason.startswith("ambiguous"), step.reason


def test_an_asynchronous_check_is_taken_at_a_later_scan_outside_the_scans_time(street) -> None:
    drive = street[0]
    loc = localizer(street, check_every=3, check_asynchronous=True)
    scans = second_pass(drive, range(2, 7))
    steps = [loc.step(scan, 100.0 + 0.5 * k) for k, (scan, _) in enumerate(scans[:-1])]
    loc.close()  # waits for the check in flight (submitted on the fourth scan): the next scan takes its outcome
    steps.append(loc.step(scans[-1][0], 102.0))
    assert all(step.accepted for step in steps), [step.reason for step in steps]
    assert not any("check" in step.timings for step in steps)
    assert [note for note in steps[-1].notes if note.startswith("check")], steps[-1].notes  # its outcome, late


def test_a_scan_from_outside_the_map_stays_searching_without_a_pose(street) -> None:
    elsewhere = other_street(2)
    loc = localizer(street)
    for k, scan in enumerate(elsewhere.scans):
        step = loc.step(scan[:, :3], 100.0 + 0.5 * k)
        assert step.state == "searching" and step.pose is None and step.covariance is None
        assert step.reason


def test_bad_input_gives_a_clear_error(tmp_path, street) -> None:
    with pytest.raises(MapError, match="no map at"):
        read_map(tmp_path / "nowhere")
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "map.pcd").write_bytes(street[1].path.read_bytes()[:200])
    with pytest.raises(InputError):
        read_map(damaged)
    with pytest.raises(ConfigError, match="localize.candidates"):
        LocalizeConfig(candidates=0)
    with pytest.raises(ConfigError, match="localize.rival_score"):
        LocalizeConfig(rival_score=1.5)
    with pytest.raises(ConfigError, match="localize.check_asynchronous"):
        LocalizeConfig(check_asynchronous=1)
    loc = localizer(street)
    with pytest.raises(RegistrationError):
        loc.step(np.full((10, 3), np.nan), 1.0)
    scan, _ = second_pass(street[0], [3])[0]
    with pytest.raises(RegistrationError, match="not in metres"):
        loc.step(scan * 1000.0, 1.0)  # millimetres
    assert loc.state == "searching"


def test_a_map_in_another_unit_or_frame_is_refused(tmp_path, street) -> None:
    from dbenet_core.io_pcd import write_pcd

    prior_map = street[1]
    assert read_map(prior_map.path.parent, frame=prior_map.frame).frame == prior_map.frame
    with pytest.raises(MapError, match="not 'odom' as expected"):
        read_map(prior_map.path.parent, frame="odom")
    folder = tmp_path / "millimetres"
    shutil.copytree(prior_map.path.parent, folder)
    write_pcd(folder / "map.pcd", prior_map.points * 1000.0)
    with pytest.raises(MapError, match="another unit"):
        read_map(folder)  # map.json's 0.1 m voxel against points 60-80 apart
    alone = tmp_path / "alone.pcd"
    write_pcd(alone, prior_map.points * 1000.0)
    with pytest.raises(MapError, match="not in metres"):
        read_map(alone)
    metadata = json.loads((folder / "map.json").read_text())
    write_pcd(folder / "map.pcd", prior_map.points)
    (folder / "map.json").write_text(json.dumps({**metadata, "voxel_m": 1.0}))
    with pytest.raises(MapError, match="another unit"):
        read_map(folder)  # a map.json that is not this map's


def test_replay_localize_writes_the_map_frame_trajectory_and_metrics(tmp_path, street) -> None:
    drive, prior_map, _ = street
    scans = second_pass(drive, range(2, 8))
    stamps = [10**9 + k * 500_000_000 for k in range(len(scans))]
    write_clouds_bag(tmp_path / "bag", [scan for scan, _ in scans], stamps, poses=("/truth", [pose for _, pose in scans]))
    metrics = replay_localize(tmp_path / "bag", tmp_path / "out", fpfh_outdoor(), prior_map.path.parent,
                              ground_truth_topic="/truth")
    counts, errors_m = metrics["counts"], metrics["errors"]["translation_m"]
    print(f"synthetic street: first fix {metrics['first_fix']['wall_s']:.1f} s (wall), tracking p50 / p95 "
          f"{metrics['tracking_latency']['p50_ms']:.0f} / {metrics['tracking_latency']['p95_ms']:.0f} ms, error p50 / max "
          f"{errors_m['p50']:.3f} / {errors_m['max']:.3f} m, counts {counts}")
    assert counts["scans"] == 6 and counts["fixes"] == 1 and counts["tracked"] == 5, counts
    assert metrics["first_fix"]["scan"] == 1 and metrics["submap_cache_hit"]
    assert metrics["errors"]["translation_m"]["max"] < 0.3 and metrics["errors"]["wrong_fixes"] == 0
    lines = (tmp_path / "out" / "trajectory_tum.txt").read_text().splitlines()
    assert len(lines) == 6 and float(lines[0].split()[0]) == pytest.approx(1.0)
    assert replay_main([str(tmp_path / "bag"), "--out", str(tmp_path / "other"), "--mode", "localize"]) == 2


def test_real_walk_scans_left_out_of_the_map_are_localised(tmp_path, shared_data) -> None:
    """hilti_os0_rate: a map from the LIO poses of the scans but every fifth, those scans localised
    from unknown poses, each on its own (a new Localizer: a first fix every time), with the shipped
    outdoor model (FPFH found 1 of 18, for too few inliers; docs/LOCALIZATION.md has the figures)."""
    from dbenet_core.datasets.kitti import read_poses
    from dbenet_core.io import read_points

    walk = shared_data / "train" / "hilti_os0_rate"
    if not walk.is_dir():
        pytest.skip(f"{walk} is absent")
    poses = read_poses(walk / "poses.txt")
    scans = sorted((walk / "velodyne").glob("*.bin"))
    held_out = list(range(0, len(scans), 5))
    mapped = [i for i in range(len(scans)) if i not in held_out]
    config = preset("outdoor")
    stamps = [10**9 + i * 500_000_000 for i in range(len(scans))]
    write_clouds_bag(tmp_path / "bag", [read_points(scans[i]) for i in mapped], [stamps[i] for i in mapped])
    build = build_map(tmp_path / "bag", config, poses=Trajectory([stamps[i] for i in mapped], poses[mapped]), voxel=0.1)
    write_map(tmp_path / "map", build)
    prior_map = read_map(tmp_path / "map")
    described = describe_submaps(prior_map, config)
    fixes, wrong, found, seconds, refusals = 0, 0, [], [], []
    for i in held_out:
        step = Localizer(prior_map, described, config).step(read_points(scans[i]), stamps[i] * 1e-9)
        seconds.append(step.timings["total"])
        if not step.accepted:
            refusals.append(f"scan {i}: {step.reason}")
            continue
        rotation, translation = transform_errors(step.pose, poses[i])
        fixes += 1
        wrong += int(translation > FIX_LIMITS[0] or rotation > FIX_LIMITS[1])
        found.append((translation, rotation))
    found = np.array(found).reshape(-1, 2)
    print(f"hilti_os0_rate: {len(described.submaps)} submaps, {fixes} fixes of {len(held_out)} held-out scans, {wrong} "
          f"wrong; error p50 / max {np.median(found[:, 0]):.3f} / {found[:, 0].max():.3f} m, "
          f"{np.median(found[:, 1]):.2f} / {found[:, 1].max():.2f} deg; fix time p50 / max {np.median(seconds):.1f} / "
          f"{max(seconds):.1f} s; refused: {refusals}")
    # 2026-12-23: 15 fixes of 18 (70, 75, 80 refused: too few inliers), within 0.05 m / 0.2 deg of the LIO
    # poses; 3.1 s p50, 6.2 s max each with the place ranking (was 6.6 / 17.6 s) on the 2 shared cores
    assert wrong == 0 and fixes >= 15 and found[:, 0].max() < 0.1
