# Double-integrator safety filter (paper Sec. VI-A, eq. 21). ROS 2 parameters file:
#   safety_filter --ros-args --params-file config/double_integrator.yaml
/**/safety_filter:    # this node in any namespace (ros2 run ... -r __ns:=/robot1)
  ros__parameters:
    method: pl_cbf            # pl_cbf | pcbf | mps | gatekeeper | backup_cbf | mi_mpc (docs/methods.md); single-fallback
                              # methods also take backup_policy: stop|up|down (gatekeeper: nominal_policy: nominal)
    model: double_integrator
    model_params: {a_max: 0.5}
    library_file: double_integrator_library.yaml
    horizon: 5.0            # s; pi_stop needs 4 s to stop from 2 m/s at 0.5 m/s^2
    dt: 0.05                # s
    integrator: rk4         # euler | rk2 | rk4 (exact: linear models only)
    alpha: 1.0              # alpha(H) = alpha * H (per-policy 'alpha' in the library overrides)
    cbf_condition: sampled  # eq. 11 over one held dt (discrete-time CBF; needs alpha * dt <= 1) | continuous
    qp_backend: closed_form # closed_form | osqp | qpsolvers (with qp_solver)
    qp_solver: osqp
    robot_radius: 0.55      # m: 0.5 m robot + 0.05 m margin for the O(dt^2) discretisation gap
    max_obstacles: 8
    fallback_command: [0.0, 0.0]
    executor: lean            # lean: our spin loop (inputs first, diagnostics when idle); single: rclpy executor
    realtime_priority: 0      # 1..99: SCHED_FIFO for the node threads (needs CAP_SYS_NICE / rtprio limit)
