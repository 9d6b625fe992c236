# Highway safety filter (paper Sec. VI-B, eqs. 22-25). ROS 2 parameters file.
/**/safety_filter:    # this node in any namespace (ros2 run ... -r __ns:=/robot1)
  ros__parameters:
    method: pl_cbf            # pl_cbf | pcbf | mps | gatekeeper | backup_cbf | mi_mpc (docs/methods.md); single-fallback
                              # methods also take backup_policy: stop|left|right (gatekeeper: nominal_policy: nominal)
    model: vehicle
    library_file: highway_library.yaml
    horizon: 3.0              # s (60 steps)
    dt: 0.05
    integrator: rk2           # explicit midpoint: <= 1 cm from RK4 over the 3 s horizon on ice, 0.8 vs 1.2 ms per step
    alpha: 5.0
    cbf_condition: sampled    # eq. 11 over one held 0.05 s step (discrete-time CBF); needs alpha * dt <= 1
    qp_backend: closed_form
    barrier_margin: 0.05      # QP keeps H >= 0.05 (sampled-data gap; certification still H > 0)
    robot_radius: 1.6         # m: 1.5 m vehicle + 0.1 m margin for the sampled-data gap
    # limited sensing (docs/methods.md, sensing frontier): obstacles are reported within 30 m (surface
    # distance); the road's obstacles are static (unseen ones too: speed 0), and every rollout keeps clear
    # of what may lie beyond the range over its first second (binds above 28 m/s)
    sensing_range: 30.0
    unseen_obstacle_speed: 0.0
    unseen_obstacle_radius: 0.0
    unseen_obstacle_window: 1.0
    max_obstacles: 4
    max_plan: 60              # rows of nominal_plan used (MPCC sends 30)
    # road edges as half-planes [nx, ny, nz, offset]: n . p >= offset + robot_radius, i.e. |py| <= 5.0 m
    # (the body's side, 0.95 m from the centre, stays 5 cm inside the +-6 m edges)
    halfplanes: [0.0, 1.0, 0.0, -6.6, 0.0, -1.0, 0.0, -6.6]
    # loss of control: |r| <= 2 rad/s, |beta| <= 45 deg; other states unbounded (+-1e9)
    state_lower: [-1.0e9, -1.0e9, -1.0e9, -2.0, -0.7853981633974483, -1.0e9, -1.0e9, -1.0e9]
    state_upper: [1.0e9, 1.0e9, 1.0e9, 2.0, 0.7853981633974483, 1.0e9, 1.0e9, 1.0e9]
    fallback_command: [0.0, -8000.0]   # straighten nothing, brake as fast as possible
    state_timeout: 0.3
    obstacles_timeout: 0.5
    friction_timeout: 0.5
    nominal_timeout: 0.3
    executor: lean            # lean: our spin loop (inputs first, diagnostics when idle); single: rclpy executor
    realtime_priority: 0      # 1..99: SCHED_FIFO for the node threads (needs CAP_SYS_NICE / rtprio limit)
