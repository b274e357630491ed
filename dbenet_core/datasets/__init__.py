"""Data set readers and writers (KITTI odometry layout, training pairs); no ROS imports."""
