# Warehouse quadrotor safety filter (paper Sec. VI-C, Table II). ROS 2 parameters file.
#   safety_filter --ros-args --params-file config/quadrotor.yaml [-p library_count:=16]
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
    barrier_margin: 1.0       # QP keeps H >= 1.0 m (certification still H > 0): a reserve for obstacles the
                              # sensor reports late (they lower H_T by 0.4-2.3 m in one step)
    moving_obstacle_margin: 0.9   # moving obstacles grown by 0.9 m (they keep 1.4 + 0.9 = 2.3 m, the research
                              # code's inflation); the pillars, known exactly, only robot_radius (docs/methods.md)
    rollout_output: positions # FilterInfo.rollouts (P, 61, 2): what markers and plots use
    obstacle_box: [2.0, 98.0, 2.0, 98.0]   # dynamic obstacles predicted to bounce off the arena walls (one mirror reflection)
    verify_step: true         # exact rollout check of the QP input, backtracking toward the policy (methods/pl_cbf.py, verify_step); pl_cbf / pcbf only
    robot_radius: 1.4         # m: 1.0 m airframe + 0.4 m (the research code's 2.3 m for everything would close the
                              # 6 m corridors between pillars to a 1.0 m QP reserve: 2 (2.3 + 1.0) > 6)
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
