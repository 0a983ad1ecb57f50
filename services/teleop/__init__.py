"""`agv teleop`: drive a robot from the keyboard (as ROS's teleop_twist_keyboard)."""
