"""Transport for large point clouds: the Fast DDS large-data profile and the reliability that
matches a topic's publishers.

The profile (``config/fastdds_large_data.xml``) is set through ``FASTRTPS_DEFAULT_PROFILES_FILE`` /
``FASTDDS_DEFAULT_PROFILES_FILE`` before ``rclpy.init``, unless the user set either already.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy

PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
PROFILE_FILE = "fastdds_large_data.xml"


def large_data_profile() -> Path:
    """Path of ``config/fastdds_large_data.xml``: the installed share folder, else the source tree."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        installed = Path(get_package_share_directory("dbenet_ros")) / "config" / PROFILE_FILE
        if installed.is_file():
            return installed
    except (ImportError, OSError, PackageNotFoundError, ValueError):
        pass
    return Path(__file__).resolve().parents[1] / "config" / PROFILE_FILE


def use_large_data_profile(environ: MutableMapping[str, str] = os.environ) -> Path | None:
    """Point Fast DDS at the large-data profile unless the user chose a profile file already.

    Must run before ``rclpy.init``. Returns the profile set, or None when the user's setting is
    kept (or the file is missing).
    """
    if any(environ.get(name) for name in PROFILE_VARIABLES):
        return None
    profile = large_data_profile()
    if not profile.is_file():
        return None
    for name in PROFILE_VARIABLES:
        environ[name] = str(profile)
    return profile


def reliability_of_publishers(node: Node, topic: str) -> ReliabilityPolicy | None:
    """Reliability to subscribe ``topic`` with so that every current publisher matches (as rosbag2 does):
    RELIABLE when all offer reliable, BEST_EFFORT when any offers best effort, None without publishers."""
    infos = node.get_publishers_info_by_topic(node.resolve_topic_name(topic))
    if not infos:
        return None
    if all(info.qos_profile.reliability == ReliabilityPolicy.RELIABLE for info in infos):
        return ReliabilityPolicy.RELIABLE
    return ReliabilityPolicy.BEST_EFFORT
