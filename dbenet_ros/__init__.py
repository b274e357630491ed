"""dbenet_ros: the rclpy registration node, offline bag replay, a bag player and the end-to-end demo.

Modules: ``register_node`` (node ``dbenet_register`` and its ``main``), ``inputs`` (the node's
subscriptions and latest-wins slot), ``qos`` (the Fast DDS large-data profile, the publishers'
reliability), ``params`` (parameters <-> RegistrationConfig), ``outputs`` (the output messages,
shared by the node and the replay), ``replay`` (offline bag -> odometry outputs), ``play_bag`` (bag
-> live topics), ``kitti2bag`` (KITTI sequence -> rosbag2), ``ground_truth`` (replay's ground
truth), ``run_figures`` (ATE / RPE, latency, plot), ``recorder`` (in-process topic recording),
``demo`` (synthetic drive through the live node).
"""
