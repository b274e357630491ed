"""ament_python package dbenet_ros: the dbenet_core library, msg_tools and the ROS 2 node."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "dbenet_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="DBENet learned point-cloud registration for ROS 2 (node, replay, library)",
    license="MIT",
    python_requires=">=3.10",
    packages=find_packages(include=["dbenet_core", "dbenet_core.*", "msg_tools", "msg_tools.*", "dbenet_ros", "dbenet_ros.*"]),
    package_data={"dbenet_core": ["model/weights/*.safetensors", "model/weights/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
    ],
    install_requires=["setuptools"],
    extras_require={"bench": ["kiss-icp>=1.3.0"]},
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "register_node = dbenet_ros.register_node:main",
            "replay = dbenet_ros.replay:main",
            "play_bag = dbenet_ros.play_bag:main",
            "dbenet = dbenet_core.cli:main",
            "kitti2bag = dbenet_ros.kitti2bag:main",
        ],
    },
)
