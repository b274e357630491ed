"""msg_tools: ROS-message-shaped tools that need no running ROS graph.

PointCloud2 <-> numpy (:mod:`msg_tools.pointcloud2`), pose / odometry / TF builders
(:mod:`msg_tools.poses`), correspondence markers (:mod:`msg_tools.markers`), diagnostics
(:mod:`msg_tools.diagnostics`), bag reading and writing through rosbags (:mod:`msg_tools.bags`),
approximate-time pairing (:mod:`msg_tools.pairing`). Every builder serves two flavours: rclpy
message classes and rosbags typestore dataclasses (:mod:`msg_tools.messages`).

msg_tools is the layer below dbenet_core: it imports nothing from dbenet_core or dbenet_ros (its
errors derive from :mod:`msg_tools.errors`, which dbenet_core.errors re-exports).
"""
