"""plcbf_ros: Policy Library Control Barrier Function safety filter (ROS-free core + thin ROS layer)."""

__version__ = "0.1.0"
