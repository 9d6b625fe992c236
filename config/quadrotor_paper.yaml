# The paper's warehouse quadrotor configuration (Sec. VI-C, Table II): the paper's library of P headings,
# no sensing frontier, the largest-H_T rule when nothing is certified. The Table II paper rows are built
# from it; config/quadrotor.yaml is the recommended configuration for a robot.
#   safety_filter --ros-args --params-file config/quadrotor_paper.yaml [-p library_count:=16]
/**/safety_filter:    # this node in any namespace (ros2 run ... -r __ns:=/robot1)
  ros__parameters:
    method: pl_cbf            # pl_cbf | mi_mpc with this library; pcbf | mps | gatekeeper | backup_cbf with
                              # library_file: quadrotor_baseline_library.yaml, backup_policy: retrace (docs/methods.md)
    model: quadrotor          # 12 states [x y z vx vy vz phi theta psi p q r], 4 motor-force deviations
    library_file: quadrotor_library.yaml   # P headings + the waypoint nominal (|Pi| = P + 1)
    library_count: 0          # 0: the library's count (P = 64); else P headings
    horizon: 4.0              # s (80 steps)
    dt: 0.05
    integrator: exact         # zero-order-hold matrix exponential of the linear model (exact for held inputs)
    unroll: 3                 # lax.scan unroll of the rollouts: ~12 % faster at P = 65 to 1025 (docs/benchmarks.md)
    alpha: 6.0
    cbf_condition: sampled    # eq. 11 over one held 0.05 s step; needs alpha * dt <= 1
    qp_backend: closed_form
    barrier_margin: 0.1       # QP keeps H >= 0.1 m (sampled-data gap; certification still H > 0)
    rollout_output: positions # FilterInfo.rollouts (P, 81, 2): what markers and plots use
    obstacle_box: [2.0, 98.0, 2.0, 98.0]   # dynamic obstacles predicted to bounce off the arena walls (one mirror reflection)
    verify_step: true         # exact rollout check of the QP input, backtracking toward the policy (methods/pl_cbf.py, verify_step); pl_cbf / pcbf only
    robot_radius: 2.3         # m: 1.0 m airframe + 1.3 m safety margin (research code)
    max_obstacles: 28         # 16 static + 12 sensed dynamic (nearest kept beyond; at most 9 were sensed at once in Table II)
    max_path: 16              # waypoints of nominal_path kept (newest)
    fallback_command: [0.0, 0.0, 0.0, 0.0]   # hover thrust, no torque
    state_timeout: 0.3
    obstacles_timeout: 0.5
    friction_timeout: 0.0     # no friction input in this scenario
    nominal_timeout: 0.3
    executor: lean
    realtime_priority: 0
