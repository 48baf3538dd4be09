"""ROS 2 on top of the planner: `convert` (message fields <-> planner arrays, no ROS needed) and
`node` (the rclpy node behind `vrlpap ros2`; rclpy is imported only when the node runs).

Install the ROS 2 client libraries with `pip install -e '.[ros]'`; see docs/ros2.md.
"""
