"""Command-line programs (demo, evaluation) built on the ROS-free core and scenarios."""
