"""ROS-free scenario worlds (obstacles, sensing, nominal planners, metrics); nodes only wrap them."""
