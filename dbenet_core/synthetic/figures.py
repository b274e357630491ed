"""Side-by-side PNGs of real and synthetic data (docs/images/synthetic_vs_*.png).

    python -m dbenet_core.synthetic.figures --data ../shared/data --out docs/images [--seed 0]

Real: a KITTI HDL-64 scan, a Hilti OS0-64 keyframe, a 3DMatch fragment (redkitchen, 2.5 cm) and a
Kinect depth frame (slambook2); synthetic: the same kinds from this package with the same seed
(and a top view of the synthetic room's four fragments, docs/images/synthetic_fragment.png).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dbenet_core.datasets.kitti import read_velodyne_bin
from dbenet_core.datasets.paths import shared_data_folder

Panel = tuple[str, np.ndarray]


def _figure(columns: int, rows: int = 2):
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5.2 * columns, 4.2 * rows))
    return figure, figure.subplots(rows, columns, squeeze=False)


def _save(figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(path, dpi=66)
    return path


def lidar_figure(panels: list[Panel], path: Path, radius: float) -> Path:
    """Per scan [N, >=3] (sensor frame, metres): a top view within ``radius`` metres coloured by
    height, and the range image (azimuth x elevation, coloured by range)."""
    figure, axes = _figure(len(panels))
    for column, (title, scan) in enumerate(panels):
        xyz = scan[:, :3]
        near = np.linalg.norm(xyz[:, :2], axis=1) <= radius
        top = axes[0, column]
        top.scatter(xyz[near, 0], xyz[near, 1], c=np.clip(xyz[near, 2], -3, 6), s=0.05, cmap="viridis", linewidths=0)
        top.set(aspect="equal", xlim=(-radius, radius), ylim=(-radius, radius),
                title=f"{title}: {len(scan)} points", xlabel="x (m)", ylabel="y (m)")
        ranges = np.linalg.norm(xyz, axis=1)
        azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
        elevation = np.degrees(np.arcsin(xyz[:, 2] / np.maximum(ranges, 1e-6)))
        image = axes[1, column]
        image.scatter(azimuth, elevation, c=np.log(np.maximum(ranges, 0.5)), s=0.1, cmap="turbo", linewidths=0)
        image.set(xlim=(-180, 180), ylim=(-47, 47), xlabel="azimuth (deg)", ylabel="elevation (deg)",
                  title="range image (colour: log range)")
    return _save(figure, path)


def fragment_figure(panels: list[Panel], path: Path) -> Path:
    """Per fragment [N, 3] (camera frame, voxelised at 2.5 cm): the camera's view (x right, y down)
    coloured by depth, and a top view (x, z)."""
    figure, axes = _figure(len(panels))
    for column, (title, points) in enumerate(panels):
        view = axes[0, column]
        view.scatter(points[:, 0], -points[:, 1], c=points[:, 2], s=0.4, cmap="turbo", vmin=0.5, vmax=3.5, linewidths=0)
        view.set(aspect="equal", xlim=(-1.6, 1.6), ylim=(-1.6, 1.6), title=f"{title}: {len(points)} points at 2.5 cm",
                 xlabel="x right (m)", ylabel="-y (m)")
        top = axes[1, column]
        top.scatter(points[:, 0], points[:, 2], c=-points[:, 1], s=0.4, cmap="viridis", linewidths=0)
        top.set(aspect="equal", xlim=(-1.6, 1.6), ylim=(0.4, 3.6), xlabel="x right (m)", ylabel="z forward (m)",
                title="top view (colour: height)")
    return _save(figure, path)


def depth_figure(panels: list[Panel], path: Path) -> Path:
    """Depth images [H, W] (metres, 0 = missing) side by side, holes in black, and their histograms."""
    figure, axes = _figure(len(panels))
    for column, (title, depth) in enumerate(panels):
        shown = np.where(depth > 0, depth, np.nan)
        axes[0, column].imshow(shown, cmap="turbo", vmin=0.4, vmax=4.5)
        axes[0, column].set_facecolor("black")
        axes[0, column].set(title=f"{title}: {np.mean(depth > 0):.0%} valid")
        axes[1, column].hist(depth[depth > 0].ravel(), bins=np.arange(0.4, 6.0, 0.02))
        axes[1, column].set(xlabel="depth (m)", ylabel="pixels")
    return _save(figure, path)


def _voxelise(points: np.ndarray, voxel: float = 0.025) -> np.ndarray:
    from dbenet_core.synthetic.fragments import voxel_average

    return voxel_average(points, voxel)[0]


def main(argv: list[str] | None = None) -> int:
    """Write the four comparison figures; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=shared_data_folder(),
                        help="the real data folder (default: DBENET_SHARED_DATA, else ../shared/data)")
    parser.add_argument("--out", type=Path, default=Path("docs/images"), help="where the PNGs go")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    import open3d as o3d

    from dbenet_core.geometry import transform_points
    from dbenet_core.synthetic.fragments import THREEDMATCH_LIKE, Fragment, camera_path, generate_indoor_scene
    from dbenet_core.synthetic.kinect import KinectNoise, kinect_depth, render_depth
    from dbenet_core.synthetic.preview import save_fragment_preview
    from dbenet_core.synthetic.room import room_scene
    from dbenet_core.synthetic.sensors import DepthCamera, Raycaster
    from dbenet_core.synthetic.walk import generate_lidar_sequence

    kitti = read_velodyne_bin(args.data / "kitti/seq00_000000_000001/000000.bin")
    street = generate_lidar_sequence("street", "hdl64", 1, seed=args.seed).scans[0]
    vlp16 = generate_lidar_sequence("street", "vlp16", 1, seed=args.seed).scans[0]
    print(lidar_figure([("real KITTI HDL-64E", kitti), ("synthetic street, hdl64", street),
                        ("synthetic street, vlp16", vlp16)], args.out / "synthetic_vs_kitti.png", 40.0))
    hilti = read_velodyne_bin(args.data / "train/hilti_os0/velodyne/000010.bin")
    walk = generate_lidar_sequence("industrial", "os0-64", 8, seed=args.seed).scans
    print(lidar_figure([("real Hilti OS0-64", hilti), ("synthetic site, os0-64, scan 0", walk[0]),
                        ("synthetic site, scan 7", walk[7])], args.out / "synthetic_vs_hilti.png", 20.0))
    real = np.load(args.data / "3dmatch/redkitchen_0_5/cloud_bin_0.npy")
    scene = generate_indoor_scene("figure", 4, seed=args.seed, **THREEDMATCH_LIKE)
    print(fragment_figure([("real 3DMatch redkitchen #0", real), ("synthetic TSDF fragment", _voxelise(scene.fragments[0].points))],
                          args.out / "synthetic_vs_3dmatch.png"))
    world = np.concatenate([transform_points(f.points, f.pose) for f in scene.fragments])
    colors = np.concatenate([f.colors for f in scene.fragments])
    print(save_fragment_preview(Fragment(world, np.eye(4), "figure", 0, colors), args.out / "synthetic_fragment.png"))
    real_depth = np.asarray(o3d.io.read_image(str(args.data / "train/slambook2_ch5_kinect/depth/000000.png"))) / 1000.0
    rng = np.random.default_rng(args.seed)
    mesh, room = room_scene(rng)
    camera = DepthCamera()
    render = render_depth(camera, Raycaster(mesh), camera_path(room, 1, 0.0, rng)[0])
    print(depth_figure([("real Kinect (slambook2)", real_depth),
                        ("synthetic Kinect", kinect_depth(render, camera, KinectNoise(), rng))],
                       args.out / "synthetic_vs_kinect.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
