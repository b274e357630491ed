# Parameters of dbenet_register (see docs/ROS.md for every parameter, its unit and range).
#   ros2 run dbenet_ros register_node --ros-args --params-file config/register_node.yaml
#   python -m dbenet_ros.register_node --ros-args --params-file config/register_node.yaml
# Every registration parameter not set here (descriptor, model, voxel_size, ransac_* ...) takes its
# value from the preset in dbenet_core/config.py; add a line to override one (descriptor: fpfh runs
# without network weights). Floating-point values need a decimal point (2.0, not 2).
dbenet_register:
  ros__parameters:
    mode: sequential
    preset: outdoor
    # One torch thread: robust when other processes share the cores (docs/BENCHMARKS.md, "Threads").
    threads: 1
    # Jump gates for a vehicle scanned at 10 Hz: the deviation from the constant-velocity prior
    # (sequential mode only: a pair in pair mode has no prior, so they do not apply there).
    max_translation: 5.0
    max_rotation_deg: 20.0
    max_consecutive_rejections: 5
    tracking: hybrid
    max_input_points: 1000000
    odom_frame: odom
    # REP 105: odometry of base_frame; empty: the clouds' frame (the sensor is the base). With a
    # base frame, base_to_sensor is the sensor's pose in it: x y z (m) roll pitch yaw (rad), e.g.
    # base_frame: base_link
    # base_to_sensor: [0.0, 0.0, 1.73, 0.0, 0.0, 0.0]
    base_frame: ""
    base_to_sensor: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    publish_tf: true
    publish_markers: true
    publish_aligned: false
    max_markers: 500
    pair_slop: 0.05
    qos_reliability: reliable
    qos_depth: 2
