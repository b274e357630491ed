"""3DMatch-like indoor fragments: a hand-held depth camera on a smooth path through a furnished room.

Each fragment fuses ``frames_per_fragment`` consecutive depth frames in the camera frame of its first
frame (the fragment frame, OpenCV axes). ``fusion="tsdf"`` is 3DMatch's recipe (:mod:`tsdf`:
Kinect-like frames, TSDF integration, surface points in the 3 m volume; :data:`THREEDMATCH_LIKE`
sets 50 frames); ``fusion="voxel"`` averages Gaussian-noise frames in voxels (fast, for tests). Both
end with an average in voxels of ``voxel_size`` metres. ``Fragment.pose`` is T_world_fragment.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from dbenet_core.geometry import invert_transform, transform_points
from dbenet_core.pointcloud import overlap_fraction
from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.kinect import KinectNoise
from dbenet_core.synthetic.meshes import SceneMesh
from dbenet_core.synthetic.options import check_count, seeded_generators, split_options
from dbenet_core.synthetic.room import Room, room_scene
from dbenet_core.synthetic.sensors import DepthCamera, Raycaster, rotate
from dbenet_core.synthetic.tsdf import TsdfOptions, tsdf_fragment

FUSIONS = ("voxel", "tsdf")
# 3DMatch's recipe: 50 Kinect-like frames per fragment fused by TSDF, 320 x 240 rays per frame.
THREEDMATCH_LIKE = {"fusion": "tsdf", "frames_per_fragment": 50, "stride": 2, "yaw_per_fragment_deg": 25.0}


@dataclass
class Fragment:
    """One fused depth fragment: ``points`` [N, 3] float32 in the fragment frame (metres), ``pose``
    T_world_fragment (4 x 4), the ``scene`` name, its ``index`` in the scene and ``colors`` [N, 3] in [0, 1]."""

    points: np.ndarray
    pose: np.ndarray
    scene: str
    index: int
    colors: np.ndarray | None = None


@dataclass
class IndoorScene:
    """A generated room: its mesh (world frame) and its fragments in path order."""

    name: str
    mesh: SceneMesh
    fragments: list[Fragment]


@dataclass
class IndoorOptions:
    """Fragment making: frames fused per fragment, camera yaw swept per fragment (degrees), output
    voxel (metres), the ``fusion`` ("voxel" or "tsdf"), the ``camera`` model, the ``kinect`` noise
    and the ``tsdf`` options (tsdf fusion only), and the hand-held ``shake`` (metres and degrees of
    frame-to-frame jitter). Consecutive fragments overlap the more, the smaller
    ``yaw_per_fragment_deg`` is relative to the camera's 62 degree field of view."""

    frames_per_fragment: int = 10
    yaw_per_fragment_deg: float = 45.0
    voxel_size: float = 0.01
    fusion: str = "voxel"
    shake: float = 0.003
    camera: DepthCamera = field(default_factory=lambda: DepthCamera(stride=2))
    kinect: KinectNoise = field(default_factory=KinectNoise)
    tsdf: TsdfOptions = field(default_factory=TsdfOptions)

    def __post_init__(self) -> None:
        check_count("frames_per_fragment", self.frames_per_fragment)
        if self.fusion not in FUSIONS:
            raise SyntheticError(f"fusion must be one of {list(FUSIONS)}, got {self.fusion!r}")
        if not self.voxel_size > 0.0:
            raise SyntheticError(f"voxel_size must be positive, got {self.voxel_size}")


def voxel_average(points: np.ndarray, voxel_size: float, *attributes: np.ndarray) -> list[np.ndarray]:
    """Mean position (and mean of each [N, D] per-point attribute) of the points [N, 3] in each
    occupied voxel of ``voxel_size`` metres. Returns [points [M, 3], *attributes [M, D]] float32,
    ordered by voxel index."""
    if not voxel_size > 0.0:
        raise SyntheticError(f"voxel_size must be positive, got {voxel_size}")
    if len(points) == 0:
        return [np.asarray(values, dtype=np.float32) for values in (points, *attributes)]
    cells = np.floor(points / voxel_size).astype(np.int64)
    cells -= cells.min(0)
    extent = cells.max(0) + 1
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return [
        np.stack([np.bincount(inverse, weights=column, minlength=len(counts)) for column in np.asarray(values).T],
                 axis=1).astype(np.float32) / counts[:, None].astype(np.float32)
        for values in (points, *attributes)
    ]


def look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R_world_camera of an OpenCV camera looking along heading ``yaw`` and elevation ``pitch``
    (radians, negative looks down), rolled by ``roll`` about its optical axis; world z is up."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    return np.stack([c * right + s * down, -s * right + c * down, forward], axis=1)


def aim_at_furniture(yaw: np.ndarray, positions: np.ndarray, height: np.ndarray, targets: np.ndarray,
                     smoothing: int = 25) -> tuple[np.ndarray, np.ndarray]:
    """Yaw and pitch (radians) per frame, turned toward the furniture in view as a person scanning a
    room does: the steady ``yaw`` [F] is pulled (by at most 30 deg) toward the targets' (x, y) [K, 2]
    within 40 deg of it and 0.8-3.5 m of the camera ``positions`` [F, 2], and the camera at ``height``
    [F] (m) looks down at them (0.6 m above the floor; 2.5 m away when nothing is in view). Both are
    smoothed over ``smoothing`` frames."""
    offsets = targets[None, :, :2] - positions[:, None, :]
    distance = np.linalg.norm(offsets, axis=2)
    delta = np.angle(np.exp(1j * (np.arctan2(offsets[..., 1], offsets[..., 0]) - yaw[:, None])))
    weight = np.exp(-(delta / np.radians(25.0)) ** 2) * (np.abs(delta) < np.radians(40.0)) * (distance > 0.8) * (distance < 3.5)
    total = weight.sum(axis=1) + 1e-2
    shift = np.clip((weight * delta).sum(axis=1) / total, -np.radians(30.0), np.radians(30.0))
    seen = ((weight * distance).sum(axis=1) + 1e-2 * 2.5) / total
    kernel = np.ones(smoothing) / smoothing
    smooth = [np.convolve(np.pad(v, smoothing // 2, mode="edge"), kernel, mode="same")[smoothing // 2:smoothing // 2 + len(v)]
              for v in (shift, seen)]
    pitch = -np.arctan2(height - 0.6, smooth[1])
    return yaw + smooth[0], np.clip(pitch, -np.radians(45.0), -np.radians(5.0))


def camera_path(room: Room, num_frames: int, yaw_per_frame: float, rng: np.random.Generator,
                shake: float = 0.0) -> np.ndarray:
    """T_world_camera [num_frames, 4, 4]: a hand-held-like sweep around the room's free centre.

    The camera circles within the free disk, turns steadily in yaw, looks toward the furniture in
    view (:func:`aim_at_furniture`, when the room lists ``targets``), and bobs in height and pitch;
    a hand's ``shake`` adds a smoothed random walk (``shake`` metres per frame, as many degrees x 100
    in rotation, e.g. 3 mm and 0.3 deg).
    """
    index = np.arange(num_frames, dtype=np.float64)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=5)
    yaw = rng.uniform(-np.pi, np.pi) + yaw_per_frame * index
    circle = 0.45 * room.free_radius * np.stack([np.cos(yaw * 0.7 + phases[0]), np.sin(yaw * 0.9 + phases[1])], axis=1)
    height = rng.uniform(1.25, 1.6) + 0.15 * np.sin(0.05 * index + phases[2])
    pitch = np.radians(-18.0 + 12.0 * np.sin(0.04 * index + phases[3]))
    if room.targets:
        yaw, aimed = aim_at_furniture(yaw, room.free_centre + circle, height, np.array(room.targets))
        pitch = aimed + np.radians(5.0 * np.sin(0.04 * index + phases[3]))
    roll = np.radians(4.0 * np.sin(0.07 * index + phases[4]))
    jitter = np.zeros((num_frames, 6))
    if shake > 0.0:
        kernel = np.ones(5) / 5.0
        walk = np.cumsum(rng.normal(0.0, 1.0, (num_frames + 4, 6)), axis=0) * 0.3 + rng.normal(0.0, 1.0, (num_frames + 4, 6))
        jitter = np.stack([np.convolve(walk[:, k], kernel, mode="valid") for k in range(6)], axis=1)[:num_frames]
        jitter *= np.array([shake] * 3 + [np.radians(100.0 * shake)] * 3)
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    for i in range(num_frames):
        poses[i, :3, :3] = look_rotation(yaw[i] + jitter[i, 3], pitch[i] + jitter[i, 4], roll[i] + jitter[i, 5])
        poses[i, :3, 3] = (*(room.free_centre + circle[i] + jitter[i, :2]), height[i] + jitter[i, 2])
    return poses


def fuse_frames(camera: DepthCamera, raycaster: Raycaster, poses: np.ndarray, voxel_size: float,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Depth frames taken at ``poses`` (T_world_camera), fused in the first frame: points, colours."""
    T_fragment_world = invert_transform(poses[0])
    points, colors = [], []
    for T_world_camera in poses:
        frame_points, frame_colors = camera.capture(raycaster, T_world_camera, rng)
        T = T_fragment_world @ T_world_camera
        points.append(rotate(frame_points, T[:3, :3]) + T[:3, 3])
        colors.append(frame_colors)
    fused_points, fused_colors = voxel_average(np.concatenate(points), voxel_size, np.concatenate(colors))
    return fused_points, fused_colors


def generate_indoor_scene(name: str, fragments: int, seed: int, stream: int = 0, progress: bool = False,
                          **options) -> IndoorScene:
    """One furnished room and ``fragments`` fragments along one camera path; deterministic in
    (``seed``, ``stream``). ``options``: fields of :class:`IndoorOptions`, :class:`DepthCamera`,
    :class:`KinectNoise` or :class:`TsdfOptions` (e.g. ``**THREEDMATCH_LIKE``)."""
    fragments = check_count("fragments", fragments)
    indoor_fields, camera_fields, kinect_fields, tsdf_fields = split_options(
        options, IndoorOptions, DepthCamera, KinectNoise, TsdfOptions)
    indoor = IndoorOptions(**indoor_fields)
    camera = DepthCamera(**{**vars(indoor.camera), **camera_fields})
    kinect = KinectNoise(**{**vars(indoor.kinect), **kinect_fields})
    tsdf = TsdfOptions(**{**vars(indoor.tsdf), **tsdf_fields})
    scene_rng, path_rng, sensor_rng = seeded_generators(seed, 3, stream=stream)
    mesh, room = room_scene(scene_rng)
    frames = indoor.frames_per_fragment
    yaw_per_frame = np.radians(indoor.yaw_per_fragment_deg) / frames
    poses = camera_path(room, fragments * frames, yaw_per_frame, path_rng, shake=indoor.shake)
    raycaster = Raycaster(mesh)
    result = []
    for index in tqdm(range(fragments), desc=name, unit="fragment", disable=not progress):
        fragment_poses = poses[index * frames:(index + 1) * frames]
        if indoor.fusion == "tsdf":
            points, colors = tsdf_fragment(camera, kinect, raycaster, fragment_poses, tsdf, sensor_rng)
            points, colors = voxel_average(points, indoor.voxel_size, colors)
        else:
            points, colors = fuse_frames(camera, raycaster, fragment_poses, indoor.voxel_size, sensor_rng)
        result.append(Fragment(points=points, pose=fragment_poses[0].copy(), scene=name, index=index, colors=colors))
    return IndoorScene(name=name, mesh=mesh, fragments=result)


def scene_name(seed: int, index: int) -> str:
    """Name of the ``index``-th synthetic room of a seed (no '@', usable in 3DMatch file names)."""
    return f"synth-s{seed}-room{index:02d}"


def generate_indoor_fragments(num_scenes: int = 1, fragments_per_scene: int = 8, seed: int = 0,
                              progress: bool = False, **options) -> list[Fragment]:
    """Fragments of ``num_scenes`` random rooms, ``fragments_per_scene`` each, scene by scene.

    Scene k depends only on (``seed``, k). ``options`` as for :func:`generate_indoor_scene`.
    """
    num_scenes = check_count("num_scenes", num_scenes)
    fragments = []
    for k in range(num_scenes):
        scene = generate_indoor_scene(scene_name(seed, k), fragments_per_scene, seed, stream=k, progress=progress,
                                      **options)
        fragments.extend(scene.fragments)
    return fragments


def overlap_ratio(points_a: np.ndarray, points_b: np.ndarray, T_b_to_a: np.ndarray, radius: float) -> float:
    """Fraction of ``points_b`` [M, 3] that, mapped into a's frame by ``T_b_to_a`` (4 x 4), lie within
    ``radius`` metres of a point of ``points_a`` [N, 3]. Zero when either cloud is empty."""
    a = np.asarray(points_a, dtype=np.float64)
    b = np.asarray(points_b, dtype=np.float64)
    T = np.asarray(T_b_to_a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or b.ndim != 2 or b.shape[1] != 3:
        raise SyntheticError(f"points must be [N, 3] arrays, got shapes {a.shape} and {b.shape}")
    if T.shape != (4, 4):
        raise SyntheticError(f"T_b_to_a must be 4 x 4, got shape {T.shape}")
    if not radius > 0.0:
        raise SyntheticError(f"radius must be positive, got {radius}")
    if len(a) == 0 or len(b) == 0:
        return 0.0
    return overlap_fraction(cKDTree(a), transform_points(b, T), radius)
