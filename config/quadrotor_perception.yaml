# Perception model of the warehouse world (plcbf-eval quadrotor --perception config/quadrotor_perception.yaml).
# Level 1: a VIO/mocap-grade state estimate, a tracker of the moving obstacles (the 16 pillars come from the
# map and are exact), 100 ms of latency. Errors are bounded (uniform in [-b, b] per component, independent
# per step). --perception-scales multiplies every error and bound (0 = exact perception).
perception:
  noise: uniform
  state_noise: {x: 0.05, y: 0.05, z: 0.05, vx: 0.05, vy: 0.05, vz: 0.05, phi: 0.005, theta: 0.005, psi: 0.005,
                p: 0.01, q: 0.01, r: 0.01}     # m, m/s, rad, rad/s
  obstacle_position_noise: 0.1   # m per axis
  obstacle_velocity_noise: 0.1   # m/s per axis (obstacles move at 3-4.5 m/s)
  obstacle_radius_bias: 0.0
  latency: 0.1                   # s, 2 steps
  compensate_latency: true
  drop_probability: 0.05
# The robust margin of the +robust rows at level 1:
#   e_x = 0.07 m (2-D position error) + 0.05 m (a 0.07 m/s velocity error decays at kp_v = 1.5: 0.07 / 1.5)
#         + attitude and rate errors (~0.03 m over the horizon) ~ 0.15 m
#   e_o = 0.1 sqrt(2) ~ 0.15 m, e_v = 0.1 sqrt(2) ~ 0.15 m/s (0.6 m at the end of the 4 s horizon)
robust:
  position_error_bound: 0.15
  obstacle_position_error_bound: 0.15
  obstacle_velocity_error_bound: 0.15
  map_obstacles_exact: true      # the pillars (zero velocity) come from the map: e_x only
