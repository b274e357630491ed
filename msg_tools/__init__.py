"""msg_tools: ROS-message-shaped tools that need no running ROS graph.

PointCloud2 <-> numpy (:mod:`msg_tools.pointcloud2`), pose / odometry / TF builders
(:mod:`msg_tools.poses`), correspondence markers (:mod:`msg_tools.markers`), diagnostics
(:mod:`msg_tools.diagnostics`), bag reading and writing through rosbags (:mod:`msg_tools.bags`),
approximate-time pairing (:mod:`msg_tools.pairing`) and the ``kitti2bag`` converter. Every builder
serves two flavours: rclpy message classes and rosbags typestore dataclasses
(:mod:`msg_tools.messages`).
"""
