# Perception model of the highway world (plcbf-eval highway --perception config/highway_perception.yaml).
# Level 1 is a realistic automotive stack: a GNSS/INS-grade state estimate, a radar/camera obstacle tracker,
# 100 ms of latency, a friction estimate that lags the surface. Errors are bounded (uniform in
# [-b, b] per component, independent per step), so the robust margin below can state what it covers.
# --perception-scales multiplies every error and bound (0 = exact perception).
perception:
  noise: uniform
  state_noise: {px: 0.05, py: 0.05, psi: 0.005, r: 0.005, beta: 0.005, V: 0.05}   # m, rad, rad/s, m/s
  obstacle_position_noise: 0.1   # m per axis
  obstacle_velocity_noise: 0.05  # m/s per axis (the obstacles are at rest: a tracker's velocity jitter)
  obstacle_radius_bias: 0.0      # m
  latency: 0.1                   # s: planner and filter see the world 2 steps late
  compensate_latency: true       # the state advanced through the commands since, obstacles by v * age
  drop_probability: 0.05         # an obstacle update lost: the previous one again
  friction_bias: 0.0
  friction_delay: 0.2            # s: the friction estimate lags the surface by 4 steps
# The robust margin of the PL-CBF:library+robust row (constraints.error_margin) at level 1:
#   e_x = 0.07 m (2-D position error) + 0.05 m (heading error 0.005 rad at 10 m/s for ~1 s until the
#         lane keeping corrects it) + 0.14 m (speed error 0.05 m/s in a braking rollout: dV V / a on dry
#         asphalt, 0.05 x 10 / 3.6) ~ 0.25 m
#   e_o = 0.1 sqrt(2) ~ 0.15 m, e_v = 0.05 sqrt(2) ~ 0.07 m/s (2-D norms of the per-axis bounds)
#   friction: for 0.2 s after the car drives onto the ice the estimate still reads the asphalt's 1.0 against
#   the ice's 0.25, an error of 0.75; the floor is the lowest friction on this road (the ice), so the margin
#   plans with the ice's friction everywhere (the floor does not scale with the level)
robust:
  position_error_bound: 0.25
  obstacle_position_error_bound: 0.15
  obstacle_velocity_error_bound: 0.07
  friction_error_bound: 0.75
  friction_floor: 0.25
