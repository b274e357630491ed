"""Synthetic scenes and sensors: indoor depth fragments (3DMatch-like: Kinect noise, TSDF fusion) and
LiDAR sequences (streets and industrial sites, real beam layouts: KITTI / Hilti-like).

Scenes are triangle meshes ray-cast with Open3D's RaycastingScene; every generator is deterministic
in its seed and returns exact ground-truth poses. Writers put the data into the public layouts
(3DMatch training and test, KITTI odometry); :mod:`parallel` makes whole sets in worker processes.
See docs/SYNTHETIC.md.
"""

from dbenet_core.synthetic.degenerate import DegenerateKind, generate_degenerate
from dbenet_core.synthetic.drive import Drive, DriveOptions, generate_drive
from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.fragments import (
    THREEDMATCH_LIKE,
    Fragment,
    IndoorOptions,
    IndoorScene,
    generate_indoor_fragments,
    generate_indoor_scene,
    overlap_ratio,
)
from dbenet_core.synthetic.kinect import KinectNoise
from dbenet_core.synthetic.lidar_models import LIDAR_MODELS, lidar_model
from dbenet_core.synthetic.meshes import SceneMesh
from dbenet_core.synthetic.parallel import synthesize_indoor, synthesize_lidar
from dbenet_core.synthetic.sensors import DepthCamera, SpinningLidar
from dbenet_core.synthetic.tsdf import TsdfOptions
from dbenet_core.synthetic.walk import generate_lidar_sequence, generate_site_walk
from dbenet_core.synthetic.writers import (
    FragmentPair,
    fragment_pairs,
    write_kitti_sequence,
    write_threedmatch_test,
    write_threedmatch_train,
)

__all__ = [
    "LIDAR_MODELS", "THREEDMATCH_LIKE", "DegenerateKind", "DepthCamera", "Drive", "DriveOptions", "Fragment",
    "FragmentPair", "IndoorOptions", "IndoorScene", "KinectNoise", "SceneMesh", "SpinningLidar", "SyntheticError",
    "TsdfOptions", "fragment_pairs", "generate_degenerate", "generate_drive", "generate_indoor_fragments",
    "generate_indoor_scene", "generate_lidar_sequence", "generate_site_walk", "lidar_model", "overlap_ratio",
    "synthesize_indoor", "synthesize_lidar", "write_kitti_sequence", "write_threedmatch_test",
    "write_threedmatch_train",
]
