"""The simulator: a ROS-free batched core (scenarios, kinematics, ORCA obstacles, sensing,
rewards, metrics) and, in `sim_node.ros`, the ROS node around it.  The core never imports rclpy."""
