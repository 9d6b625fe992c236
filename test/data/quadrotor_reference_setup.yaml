# The warehouse filter the NumPy reference tests are written for: config/quadrotor.yaml with one inflation
# for every obstacle (robot_radius 2.3 m = 1.0 m airframe + 1.3 m), barrier_margin 0.1 and no
# moving_obstacle_margin. The shipped config/quadrotor.yaml splits the inflation (docs/methods.md).
/**/safety_filter:    # this node in any namespace (ros2 run ... -r __ns:=/robot1)
  ros__parameters:
    method: pl_cbf            # pl_cbf | mi_mpc with this library; pcbf | mps | gatekeeper | backup_cbf with
                              # library_file: quadrotor_baseline_library.yaml, backup_policy: retrace (docs/methods.md)
    model: quadrotor          # 12 states [x y z vx vy vz phi theta psi p q r], 4 motor-force deviations
    library_file: quadrotor_recommended_library.yaml   # 87 policies: headings at 1.5, 3, 4.5 m/s, swerve-then-brake,
                              # retreat, stop, nominal (agile, stable gains); the paper's: quadrotor_library.yaml
    library_count: 0          # 0: the library's counts; else every entry with a count gets this one
    horizon: 3.0              # s (60 steps; the paper's 4.0 s: 2/50 collisions against 0/50 on the same trials
                              # with 13 m sensing, docs/reproduce.md: the rollouts' last second is where
                              # obstacles the sensor cannot see yet invalidate them)
    dt: 0.05
    integrator: exact         # zero-order-hold matrix exponential of the linear model (exact for held inputs)
    alpha: 6.0
    cbf_condition: sampled    # eq. 11 over one held 0.05 s step; needs alpha * dt <= 1
    qp_backend: closed_form
    barrier_margin: 0.1       # QP keeps H >= 0.1 m (sampled-data gap; certification still H > 0)
    rollout_output: positions # FilterInfo.rollouts (P, 61, 2): what markers and plots use
    obstacle_box: [2.0, 98.0, 2.0, 98.0]   # dynamic obstacles predicted to bounce off the arena walls (one mirror reflection)
    verify_step: true         # exact rollout check of the QP input, backtracking toward the policy (methods/pl_cbf.py, verify_step); pl_cbf / pcbf only
    robot_radius: 2.3         # m: 1.0 m airframe + 1.3 m safety margin (research code)
    # Limited sensing (sensing_range, unseen_obstacle_*: docs/methods.md, sensing frontier) and
    # uncertified_selection: latest_violation are available but off here: with the previous library on 50
    # seed-0 trials, latest_violation raised collisions from 4 to 12 (docs/reproduce.md, the recommended
    # configuration: this file collides in 0/100 seed-0 trials at 13 m sensing, the paper's in 9/100)
    max_obstacles: 28         # 16 static + 12 sensed dynamic (nearest kept beyond; at most 9 were sensed at once in Table II)
    max_path: 16              # waypoints of nominal_path kept (newest)
    fallback_command: [0.0, 0.0, 0.0, 0.0]   # hover thrust, no torque
    state_timeout: 0.3
    obstacles_timeout: 0.5
    friction_timeout: 0.0     # no friction input in this scenario
    nominal_timeout: 0.3
    executor: lean
    realtime_priority: 0
