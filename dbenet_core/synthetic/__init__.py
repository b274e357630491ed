"""Synthetic scenes and sensors: indoor depth fragments (3DMatch-like) and street LiDAR drives (KITTI-like).

Scenes are triangle meshes ray-cast with Open3D's RaycastingScene; every generator is deterministic
in its seed and returns exact ground-truth poses. Writers put the data into the public layouts
(3DMatch training and test, KITTI odometry). See docs/SYNTHETIC.md.
"""

from dbenet_core.synthetic.drive import Drive, DriveOptions, generate_drive
from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.fragments import (
    Fragment,
    IndoorOptions,
    IndoorScene,
    generate_indoor_fragments,
    generate_indoor_scene,
    overlap_ratio,
)
from dbenet_core.synthetic.meshes import SceneMesh
from dbenet_core.synthetic.sensors import DepthCamera, SpinningLidar
from dbenet_core.synthetic.writers import (
    FragmentPair,
    fragment_pairs,
    write_kitti_sequence,
    write_threedmatch_test,
    write_threedmatch_train,
)

__all__ = [
    "DepthCamera", "Drive", "DriveOptions", "Fragment", "FragmentPair", "IndoorOptions", "IndoorScene", "SceneMesh",
    "SpinningLidar", "SyntheticError", "fragment_pairs", "generate_drive", "generate_indoor_fragments",
    "generate_indoor_scene", "overlap_ratio", "write_kitti_sequence", "write_threedmatch_test",
    "write_threedmatch_train",
]
