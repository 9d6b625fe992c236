"""ROS 2 glue for plcbf_ros: message conversions and MCAP bag I/O."""
