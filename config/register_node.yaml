# Parameters of dbenet_register (see docs/ROS.md for every parameter, its unit, range and default).
#   ros2 run dbenet_ros register_node --ros-args --params-file config/register_node.yaml
#   python -m dbenet_ros.register_node --ros-args --params-file config/register_node.yaml
# Only what differs from the code's defaults is set here: every other parameter (mode, descriptor,
# model, voxel_size, ransac_*, frames, QoS ...) takes its default from dbenet_ros/params.py and the
# preset in dbenet_core/config.py; add a line to override one (descriptor: fpfh runs without
# network weights; the launch file sets mode). Floating-point values need a decimal point.
dbenet_register:
  ros__parameters:
    preset: outdoor
    # One torch thread: robust when other processes share the cores (docs/BENCHMARKS.md, "Threads").
    threads: 1
    # Jump gates for a vehicle scanned at 10 Hz: the deviation from the constant-velocity prior
    # (sequential mode only: a pair in pair mode has no prior, so they do not apply there).
    max_translation: 5.0
    max_rotation_deg: 20.0
    # REP 105: odometry of base_frame; by default the clouds' frame (the sensor is the base). With a
    # base frame, base_to_sensor is the sensor's pose in it: x y z (m) roll pitch yaw (rad), e.g.
    # base_frame: base_link
    # base_to_sensor: [0.0, 0.0, 1.73, 0.0, 0.0, 0.0]
