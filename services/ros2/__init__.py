"""`agv ros2`: the stack as ROS 2 topics over zenoh, on rmw_zenoh's keys (core / node / cli)."""
