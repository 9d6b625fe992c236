# Perception model of the highway world (plcbf-eval highway --perception config/highway_perception.yaml).
# Level 1 is a realistic automotive stack: GNSS/INS-grade state estimate, a radar/camera obstacle tracker,
# a friction estimator that lags. Every error is scaled by --perception-scales (0 = exact perception).
perception:
  noise: gaussian                # independent per step; gaussian: the values are standard deviations
  state_noise: {px: 0.05, py: 0.05, psi: 0.005, r: 0.005, beta: 0.005, V: 0.05}   # m, rad, rad/s, m/s
  obstacle_position_noise: 0.1   # m per axis
  obstacle_velocity_noise: 0.05  # m/s per axis (the obstacles are at rest: a tracker's velocity jitter)
  obstacle_radius_bias: 0.0      # m
  latency: 0.1                   # s: planner and filter see the world 2 steps late
  compensate_latency: true       # the state advanced through the commands since, obstacles by v * age
  drop_probability: 0.05         # an obstacle update lost: the previous one again
  friction_bias: 0.0
  friction_delay: 0.2            # s: the friction estimate lags the surface by 4 steps
# The robust margin of the PL-CBF:library+robust row (constraints.error_margin) at level 1: about 3 sigma
# of the norm of a 2-D error (3.4 sigma), the robot's from its position noise and its heading noise over the
# horizon (0.005 rad x 10 m/s x ~1 s before the lane-keeping corrects it: 0.05 m).
robust:
  position_error_bound: 0.25
  obstacle_position_error_bound: 0.35
  obstacle_velocity_error_bound: 0.17
