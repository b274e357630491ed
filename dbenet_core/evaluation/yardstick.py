"""The real-data yardstick: dbenet next to FPFH on every real pair with ground truth, at random poses.

``dbenet eval real --shared-data ../shared/data`` (:mod:`dbenet_core.evaluation.cli`) runs both
descriptors through the one
:func:`~dbenet_core.registration.register_features` core with the presets' settings (``indoor``
for depth-camera data, ``outdoor`` for LiDAR) on four groups of real pairs:

- ``3dmatch``: the two 3DMatch pairs of ``3dmatch/`` (indoor);
- ``kinect``: the five RGB-D frames of ``train/slambook2_ch5_kinect`` fused with Open3D's TSDF
  integration (a uniform 2 cm volume) into fragments ({0, 1} / {2, 3, 4} and {0, 1, 2} / {3, 4}),
  each in the frame of its first camera (indoor);
- ``kitti``: the KITTI pair of ``kitti/`` against its ICP-refined reference (outdoor);
- ``hilti``: the Hilti OS0 keyframes 20-29 of ``train/hilti_os0``: every other one (20, 22, ...)
  paired with the keyframe 1, 2 and 4 later within 20-29 (12 pairs, 1.3-5 m apart; outdoor);
- ``hilti_wide``: every pair of the keyframes 20-29 that lie 5-11 m apart (21 pairs, 4-87 deg;
  outdoor): wide baselines, few descriptor matches, and the corridor's 4 m alias.
  Keyframes 0-19 are training data (docs/MODELS.md) and never enter the yardstick.

Each pair is registered at its recorded pose and under ``poses`` seeded random re-posings of the
source: any rotation about its centroid for depth-camera data, a yaw about the sensor plus a
horizontal shift of up to 5 m for LiDAR. A trial succeeds when RE < 15 deg and TE < 0.3 m indoors,
RRE < 5 deg and RTE < 2 m for LiDAR ("precise": < 1 deg and < 0.3 m). The inlier ratio is the
fraction of the matched keypoints within 0.10 m (indoor) / 1.2 m (LiDAR) of each other under the
ground truth, as in training validation. With ``--walk`` the Hilti keyframes 20-29 are also run as
sequential odometry with each descriptor (the learned registration on every scan, as ``replay
-p tracking:=learned`` runs it, through the same :class:`~dbenet_core.odometry.Odometry`): scans
accepted and ATE against the LIO poses.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from dbenet_core.config import RegistrationConfig
from dbenet_core.evaluation.metrics import MATCH_INLIER_DISTANCE, SUCCESS_LIMITS, inlier_ratio
from dbenet_core.geometry import transform_errors, transform_points
from dbenet_core.presets import preset

REAL_GROUPS = ("3dmatch", "kinect", "kitti", "hilti", "hilti_wide")
# "rooms": synthetic training-layout rooms, only for choosing a model's FPFH weight (bench/fpfh_weight.py)
GROUP_SETTING = {"3dmatch": "indoor", "kinect": "indoor", "kitti": "outdoor", "hilti": "outdoor", "hilti_wide": "outdoor",
                 "rooms": "indoor"}
PRECISE_LIMITS = (1.0, 0.3)
LIDAR_MAX_SHIFT_M = 5.0
HILTI_TEST_FRAMES = range(20, 30)
HILTI_GAPS = (1, 2, 4)
HILTI_TARGET_STRIDE = 2
HILTI_WIDE_BASELINE_M = (5.0, 11.0)
KINECT_SPLITS = ((0, 1), (2, 3, 4)), ((0, 1, 2), (3, 4))
# Open3D 0.20's ScalableTSDFVolume extracts no points from these frames; a UniformTSDFVolume over the
# frames' bounds at 2 cm (below the indoor preset's 2.5 cm voxels) does.
TSDF_VOXEL_M, TSDF_TRUNCATION_M, KINECT_MAX_DEPTH_M = 0.02, 0.06, 4.0
THREEDMATCH_PAIRS = (("geotransformer_demo", "src.npy", "ref.npy", "gt.npy"),
                     ("redkitchen_0_5", "cloud_bin_5.npy", "cloud_bin_0.npy", "gt_T_5_to_0.txt"))


@dataclass(frozen=True)
class RealPair:
    """A real pair: ``source`` and ``target`` ``[N, 3]`` metres in their own frames, and the ground
    truth ``T_target_source``."""

    group: str
    name: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray


@dataclass
class Trial:
    """One registration of one pair at one pose with one descriptor (errors in deg and m), with the
    evidence the gates judged (:class:`dbenet_core.gates.Evidence`) and the reason of a rejection."""

    group: str
    pair: str
    pose: int
    descriptor: str
    accepted: bool
    success: bool
    precise: bool
    inlier_ratio: float
    rotation_error_deg: float
    translation_error_m: float
    seconds: float
    ambiguity: float = 0.0
    num_inliers: int = 0
    overlap: float = 0.0
    overlap_points: int = 0
    reason: str | None = None


def kinect_fragments(folder: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """TSDF-fused fragments of the RGB-D frames in ``folder``: (frames, points [N, 3] in the frame of
    the fragment's first camera, T_world_camera of that camera), for each half of ``KINECT_SPLITS``."""
    import open3d as o3d

    intrinsics = json.loads((folder / "intrinsics.json").read_text())
    camera = o3d.camera.PinholeCameraIntrinsic(intrinsics["width"], intrinsics["height"], intrinsics["fx"],
                                               intrinsics["fy"], intrinsics["cx"], intrinsics["cy"])
    poses = np.loadtxt(folder / "poses_icp.txt").reshape(-1, 4, 4)
    depth_paths = sorted((folder / "depth").glob("*.png"))
    color_paths = sorted((folder / "color").glob("*.png"))
    fragments = []
    for split in KINECT_SPLITS:
        for frames in split:
            images = [o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.io.read_image(str(color_paths[frame])), o3d.io.read_image(str(depth_paths[frame])),
                depth_scale=intrinsics["depth_scale"], depth_trunc=KINECT_MAX_DEPTH_M, convert_rgb_to_intensity=False)
                for frame in frames]
            extrinsics = [np.linalg.inv(poses[frame]) for frame in frames]
            corners = np.concatenate([np.asarray(o3d.geometry.PointCloud.create_from_rgbd_image(image, camera, extrinsic)
                                                 .get_axis_aligned_bounding_box().get_box_points())
                                      for image, extrinsic in zip(images, extrinsics)])
            origin = corners.min(axis=0) - TSDF_TRUNCATION_M
            length = float((corners.max(axis=0) - origin).max()) + TSDF_TRUNCATION_M
            volume = o3d.pipelines.integration.UniformTSDFVolume(
                length=length, resolution=int(np.ceil(length / TSDF_VOXEL_M)), sdf_trunc=TSDF_TRUNCATION_M,
                color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin=origin)
            for image, extrinsic in zip(images, extrinsics):
                volume.integrate(image, camera, extrinsic)
            world = np.asarray(volume.extract_point_cloud().points)
            anchor = poses[frames[0]]
            fragments.append(("".join(map(str, frames)), transform_points(world, np.linalg.inv(anchor)), anchor))
    return fragments


def load_pairs(shared_data: Path, groups: tuple[str, ...], hilti_frames: range = HILTI_TEST_FRAMES) -> list[RealPair]:
    """The real pairs of the chosen ``groups`` under ``shared_data`` (``../shared/data``); the Hilti
    pairs are made of ``hilti_frames`` (default the test keyframes 20-29; 0-19 are training data,
    which only ``bench/fpfh_weight.py`` reads, to choose a model's FPFH weight)."""
    from dbenet_core.datasets.kitti import KittiSequence
    from dbenet_core.io import read_points, read_transform

    shared_data = Path(shared_data)
    pairs: list[RealPair] = []
    if "3dmatch" in groups:
        for folder, source, target, truth in THREEDMATCH_PAIRS:
            root = shared_data / "3dmatch" / folder
            pairs.append(RealPair("3dmatch", folder, read_points(root / source)[:, :3],
                                  read_points(root / target)[:, :3], read_transform(root / truth)))
    if "kinect" in groups:
        fragments = kinect_fragments(shared_data / "train" / "slambook2_ch5_kinect")
        for (name0, points0, pose0), (name1, points1, pose1) in zip(fragments[::2], fragments[1::2]):
            pairs.append(RealPair("kinect", f"{name1}->{name0}", points1, points0, np.linalg.inv(pose0) @ pose1))
    if "kitti" in groups:
        root = shared_data / "kitti" / "seq00_000000_000001"
        pairs.append(RealPair("kitti", "seq00_000001->000000", read_points(root / "000001.bin")[:, :3],
                              read_points(root / "000000.bin")[:, :3], read_transform(root / "T_velo1_to_velo0_icp.txt")))
    if "hilti" in groups or "hilti_wide" in groups:
        folder = shared_data / "train" / "hilti_os0"
        sequence = KittiSequence.from_dir(folder, folder / "poses.txt")
        poses = sequence.poses_velo

        def hilti_pair(group: str, source: int, target: int) -> RealPair:
            return RealPair(group, f"{source:02d}->{target:02d}", sequence.scan(source)[:, :3],
                            sequence.scan(target)[:, :3], np.linalg.inv(poses[target]) @ poses[source])

        if "hilti" in groups:
            pairs += [hilti_pair("hilti", target + gap, target) for gap in HILTI_GAPS
                      for target in hilti_frames[::HILTI_TARGET_STRIDE] if target + gap in hilti_frames]
        if "hilti_wide" in groups:
            low, high = HILTI_WIDE_BASELINE_M
            pairs += [hilti_pair("hilti_wide", source, target) for target in hilti_frames for source in hilti_frames
                      if source > target and low <= np.linalg.norm(poses[source][:3, 3] - poses[target][:3, 3]) <= high]
    return pairs


def room_pairs(root: Path) -> list[RealPair]:
    """The overlapping fragment pairs of an FCGF 3DMatch training layout (e.g. synthetic rooms kept
    out of a model's training) as pairs of group ``rooms``, for choosing weights, never for the yardstick."""
    from dbenet_core.datasets.training_pairs import load_npz_points, threedmatch_records

    return [RealPair("rooms", record.name, load_npz_points(record.source0), load_npz_points(record.source1), record.T_1_0)
            for record in threedmatch_records(root)]


def random_pose(setting: str, source: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A 4 x 4 re-posing of ``source``: any rotation about its centroid (indoor), or a yaw about the
    sensor origin and a horizontal shift of up to ``LIDAR_MAX_SHIFT_M`` metres (outdoor)."""
    T = np.eye(4)
    if setting == "indoor":
        centre = source.mean(axis=0)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = centre - T[:3, :3] @ centre
    else:
        T[:3, :3] = Rotation.from_euler("z", rng.uniform(0.0, 360.0), degrees=True).as_matrix()
        heading = rng.uniform(0.0, 2.0 * np.pi)
        T[:2, 3] = rng.uniform(0.0, LIDAR_MAX_SHIFT_M) * np.array([np.cos(heading), np.sin(heading)])
    return T


def run_trials(pairs: list[RealPair], descriptors: dict[str, dict[str, RegistrationConfig]], poses: int,
               seed: int = 0, progress: bool = True) -> list[Trial]:
    """Register every pair at its recorded pose (pose 0) and at ``poses`` random ones with each
    descriptor (label -> {setting: config}); the target is described once per pair and descriptor."""
    from dbenet_core.features import compute_features
    from dbenet_core.registration import register_features

    trials = []
    bar = tqdm(total=len(pairs) * (poses + 1) * len(descriptors), desc="yardstick", unit="reg", disable=not progress)
    for pair_index, pair in enumerate(pairs):
        setting = GROUP_SETTING[pair.group]
        max_rotation, max_translation = SUCCESS_LIMITS[setting]
        for label, configs in descriptors.items():
            config = configs[setting]
            began = time.perf_counter()
            target_features = compute_features(pair.target, config, "target")
            target_seconds = time.perf_counter() - began
            for pose in range(poses + 1):
                rng = np.random.default_rng([seed, pair_index, pose])
                T_moved = np.eye(4) if pose == 0 else random_pose(setting, pair.source, rng)
                truth = pair.T_target_source @ np.linalg.inv(T_moved)
                began = time.perf_counter()
                source_features = compute_features(transform_points(pair.source, T_moved), config, "source")
                result = register_features(source_features, target_features, config)
                seconds = time.perf_counter() - began + target_seconds
                rotation_error, translation_error = transform_errors(result.transformation, truth)
                trials.append(Trial(
                    pair.group, pair.name, pose, label, bool(result.accepted),
                    rotation_error < max_rotation and translation_error < max_translation,
                    rotation_error < PRECISE_LIMITS[0] and translation_error < PRECISE_LIMITS[1],
                    inlier_ratio(*result.matched_points(), truth, MATCH_INLIER_DISTANCE[setting]), rotation_error, translation_error, seconds,
                    result.ambiguity, result.num_inliers, result.fitness, result.overlap_points, result.reason))
                bar.update()
    bar.close()
    return trials


def hilti_walk(shared_data: Path, descriptors: dict[str, dict[str, RegistrationConfig]]) -> dict[str, dict[str, float]]:
    """Sequential odometry over the Hilti keyframes 20-29 (1.5 s apart) with each descriptor, the
    learned registration on every scan (``tracking: learned``, as ``replay`` runs it): label ->
    {"scans", "accepted", "ate_m"} (ATE after SE(3) alignment against the LIO poses)."""
    from dbenet_core.config import OdometryConfig
    from dbenet_core.datasets.kitti import KittiSequence, read_times
    from dbenet_core.evaluation.metrics import absolute_trajectory_error
    from dbenet_core.odometry import Odometry

    folder = Path(shared_data) / "train" / "hilti_os0"
    sequence = KittiSequence.from_dir(folder, folder / "poses.txt")
    frames = list(HILTI_TEST_FRAMES)
    truth = np.linalg.inv(sequence.poses_velo[frames[0]]) @ sequence.poses_velo[frames]
    stamps = read_times(folder / "times.txt")[frames]
    walks = {}
    for label, configs in descriptors.items():
        odometry = Odometry(configs["outdoor"], OdometryConfig(tracking="learned"))
        steps = [odometry.register_frame(sequence.scan(frame)[:, :3], float(stamp), "os0")
                 for frame, stamp in zip(frames, stamps)]
        poses = np.stack([step.pose for step in steps])
        walks[label] = {"scans": len(frames), "accepted": sum(step.accepted for step in steps[1:]),
                        "ate_m": float(absolute_trajectory_error(poses, truth).rmse)}
        odometry.close()
    return walks


def _figures(trials: list[Trial]) -> dict[str, float]:
    successful = [t for t in trials if t.success] or trials
    return {"trials": len(trials),
            "success": float(np.mean([t.success for t in trials])),
            "precise": float(np.mean([t.precise for t in trials])),
            "accepted": float(np.mean([t.accepted for t in trials])),
            "inlier_ratio": float(np.mean([t.inlier_ratio for t in trials])),
            "median_rotation_error_deg": float(np.median([t.rotation_error_deg for t in successful])),
            "median_translation_error_m": float(np.median([t.translation_error_m for t in successful])),
            "median_seconds": float(np.median([t.seconds for t in trials])),
            **{f"{truth}_{verdict}": sum((t.success == (truth == "right")) and (t.accepted == (verdict == "accepted"))
                                         for t in trials)
               for truth in ("right", "wrong") for verdict in ("accepted", "rejected")}}


def summarise(trials: list[Trial]) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """group -> descriptor -> {"random": figures at the random poses, "unmoved": at the recorded pose}."""
    summary: dict = {}
    for group in dict.fromkeys(t.group for t in trials):
        for descriptor in dict.fromkeys(t.descriptor for t in trials):
            rows = [t for t in trials if t.group == group and t.descriptor == descriptor]
            summary.setdefault(group, {})[descriptor] = {
                "random": _figures([t for t in rows if t.pose > 0] or rows),
                "unmoved": _figures([t for t in rows if t.pose == 0])}
    return summary


def render_markdown(summary: dict, reference: str = "fpfh") -> str:
    """The yardstick's table: per group and descriptor, random-pose figures, the unmoved success,
    and the success and inlier-ratio ratios against ``reference``."""
    lines = ["| group | descriptor | success (random) | success (unmoved) | precise | accepted | inlier ratio "
             "| median RE deg / TE m | median s | success / IR vs " + reference + " |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for group, rows in summary.items():
        base = rows.get(reference, {}).get("random")
        for descriptor, figures in rows.items():
            moved, unmoved = figures["random"], figures["unmoved"]
            ratio = "" if base is None or descriptor == reference else (
                f"{_ratio(moved['success'], base['success'])} / {_ratio(moved['inlier_ratio'], base['inlier_ratio'])}")
            lines.append(
                f"| {group} | {descriptor} | {moved['success']:.2f} ({moved['trials']}) | {unmoved['success']:.2f} "
                f"({unmoved['trials']}) | {moved['precise']:.2f} | {moved['accepted']:.2f} | {moved['inlier_ratio']:.3f} "
                f"| {moved['median_rotation_error_deg']:.2f} / {moved['median_translation_error_m']:.3f} "
                f"| {moved['median_seconds']:.2f} | {ratio} |")
    return "\n".join(lines) + "\n"


def render_confusion(summary: dict) -> str:
    """Per group and descriptor, over every trial (recorded and random poses): right / wrong (the
    success limits) x accepted / rejected by the gates."""
    lines = ["| group | descriptor | right, accepted | right, rejected | wrong, accepted | wrong, rejected |",
             "|---|---|---|---|---|---|"]
    for group, rows in summary.items():
        for descriptor, figures in rows.items():
            counts = [figures["random"][key] + figures["unmoved"][key]
                      for key in ("right_accepted", "right_rejected", "wrong_accepted", "wrong_rejected")]
            lines.append(f"| {group} | {descriptor} | " + " | ".join(map(str, counts)) + " |")
    return "\n".join(lines) + "\n"


def _ratio(value: float, reference: float) -> str:
    return f"{value / reference:.2f}x" if reference > 0 else ("=" if value == 0 else "inf")


def descriptor_configs(models: dict[str, str | None], threads: int | None = None) -> dict[str, dict[str, RegistrationConfig]]:
    """label -> {setting: preset config}: ``dbenet`` with the shipped model of each preset unless a
    checkpoint is given (``models['indoor' | 'outdoor']``) and its own FPFH weight, ``network`` the
    same model's network alone (FPFH weight 0), and ``fpfh``."""
    configs: dict[str, dict[str, RegistrationConfig]] = {"dbenet": {}, "network": {}, "fpfh": {}}
    for setting in ("indoor", "outdoor"):
        base = preset(setting)
        model = models.get(setting) or base.descriptor.model
        descriptor = dataclasses.replace(base.descriptor, model=model, threads=threads)
        configs["dbenet"][setting] = base.replace(descriptor=dataclasses.replace(descriptor, name="dbenet"))
        configs["network"][setting] = base.replace(descriptor=dataclasses.replace(descriptor, name="dbenet", fpfh_weight=0.0))
        configs["fpfh"][setting] = base.replace(descriptor=dataclasses.replace(descriptor, name="fpfh"))
    return configs
