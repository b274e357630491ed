"""small_gicp against Open3D's ICP for the tracking half of sequential odometry (issue 18).

    .venv/bin/python bench/icp_libraries.py [--threads 2] [--drive-scans 30]

On consecutive scan pairs of the shared KITTI pair, the Hilti keyframes (KITTI layout with poses)
and the synthetic drive, each library registers the new scan to the previous one from the
constant-velocity guess (the previous pair's true motion; identity for the single KITTI pair).
Timed per pair: the new scan's preparation (downsampling, normals / covariances, k-d tree where
the method needs one for the source) plus the alignment; the target's preparation is reused, as in
tracking. Errors against the truth: translation (m) and rotation (deg) of ``T_est^-1 T_true``.
Prints a Markdown table (docs/BENCHMARKS.md "Tracking ICP").
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import open3d as o3d
import small_gicp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbenet_core.datasets.kitti import read_poses  # noqa: E402
from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_core.geometry import invert_transform, rotation_error_deg  # noqa: E402
from dbenet_core.synthetic import generate_drive  # noqa: E402

DATA = shared_data_folder()


def sequence_kitti() -> tuple[list[np.ndarray], np.ndarray]:
    folder = DATA / "kitti" / "seq00_000000_000001"
    scans = [np.fromfile(folder / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)[:, :3] for i in (0, 1)]
    motion = np.loadtxt(folder / "T_velo1_to_velo0.txt")
    return scans, np.stack([np.eye(4), motion])


def sequence_hilti() -> tuple[list[np.ndarray], np.ndarray]:
    folder = DATA / "train" / "hilti_os0"
    files = sorted((folder / "velodyne").glob("*.bin"))
    scans = [np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3] for path in files]
    return scans, read_poses(folder / "poses.txt")


def sequence_drive(num_scans: int) -> tuple[list[np.ndarray], np.ndarray]:
    drive = generate_drive(num_scans, seed=0)
    return [scan[:, :3] for scan in drive.scans], drive.poses


def crop(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    distance = np.linalg.norm(points, axis=1)
    return np.ascontiguousarray(points[(distance >= min_range) & (distance <= max_range)], dtype=np.float64)


def small_gicp_method(kind: str, threads: int) -> tuple[Callable, Callable]:
    def prepare(points: np.ndarray, voxel: float) -> tuple:
        return small_gicp.preprocess_points(points, downsampling_resolution=voxel, num_threads=threads)

    def align(source: tuple, target: tuple, guess: np.ndarray, distance: float) -> np.ndarray:
        result = small_gicp.align(target[0], source[0], target[1], init_T_target_source=guess,
                                  registration_type=kind, max_correspondence_distance=distance, num_threads=threads)
        return np.asarray(result.T_target_source)

    return prepare, align


def open3d_method(kind: str) -> tuple[Callable, Callable]:
    def prepare(points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
        search = o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=20)
        cloud.estimate_normals(search)
        if kind == "gicp":
            cloud.estimate_covariances(search)
        return cloud

    def align(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, guess: np.ndarray,
              distance: float) -> np.ndarray:
        pipelines = o3d.pipelines.registration
        estimation = (pipelines.TransformationEstimationForGeneralizedICP() if kind == "gicp"
                      else pipelines.TransformationEstimationPointToPlane())
        criteria = pipelines.ICPConvergenceCriteria(max_iteration=20)
        register = pipelines.registration_generalized_icp if kind == "gicp" else pipelines.registration_icp
        return np.asarray(register(source, target, distance, guess, estimation, criteria).transformation)

    return prepare, align


def run(method: tuple[Callable, Callable], scans: list[np.ndarray], poses: np.ndarray, voxel: float,
        distance: float) -> dict[str, float]:
    prepare, align = method
    previous = prepare(scans[0], voxel)
    seconds, translation, rotation = [], [], []
    for index in range(1, len(scans)):
        truth = invert_transform(poses[index - 1]) @ poses[index]
        guess = np.eye(4) if index == 1 else invert_transform(poses[index - 2]) @ poses[index - 1]
        started = time.perf_counter()
        current = prepare(scans[index], voxel)
        estimate = align(current, previous, guess, distance)
        seconds.append(time.perf_counter() - started)
        error = invert_transform(estimate) @ truth
        translation.append(float(np.linalg.norm(error[:3, 3])))
        rotation.append(rotation_error_deg(error[:3, :3], np.eye(3)))
        previous = current
    return {"p50_ms": 1e3 * float(np.median(seconds)), "p95_ms": 1e3 * float(np.percentile(seconds, 95)),
            "te_median_m": float(np.median(translation)), "te_max_m": float(np.max(translation)),
            "re_median_deg": float(np.median(rotation)), "re_max_deg": float(np.max(rotation))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--drive-scans", type=int, default=30)
    args = parser.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    sequences = {  # name: (scans, poses, voxel m, ICP correspondence distance m, range crop m)
        "KITTI 00 pair": (*sequence_kitti(), 0.5, 1.5, (2.0, 80.0)),
        "Hilti OS0 keyframes": (*sequence_hilti(), 0.25, 1.0, (0.5, 40.0)),
        f"synthetic drive ({args.drive_scans} scans)": (*sequence_drive(args.drive_scans), 0.5, 1.5, (2.0, 80.0)),
    }
    methods = {
        "small_gicp GICP": small_gicp_method("GICP", args.threads),
        "small_gicp point-to-plane": small_gicp_method("PLANE_ICP", args.threads),
        "Open3D point-to-plane": open3d_method("plane"),
        "Open3D GICP": open3d_method("gicp"),
    }
    print("| sequence | method | p50 ms | p95 ms | TE median / max (m) | RE median / max (deg) |")
    print("|---|---|---|---|---|---|")
    for name, (scans, poses, voxel, distance, (near, far)) in sequences.items():
        scans = [crop(scan, near, far) for scan in scans]
        for method_name, method in methods.items():
            figures = run(method, scans, poses, voxel, distance)
            print(f"| {name} ({len(scans) - 1} pairs, voxel {voxel} m) | {method_name} | {figures['p50_ms']:.1f} | "
                  f"{figures['p95_ms']:.1f} | {figures['te_median_m']:.3f} / {figures['te_max_m']:.3f} | "
                  f"{figures['re_median_deg']:.3f} / {figures['re_max_deg']:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
