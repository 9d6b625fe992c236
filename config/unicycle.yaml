# Safety filter for a velocity-commanded mobile base (kinematic unicycle; Twist through the
# twist_adapter node). ROS 2 parameters file:
#   safety_filter --ros-args --params-file config/unicycle.yaml
#   twist_adapter --ros-args -p stamped:=false      # cmd_vel_nominal (Twist) -> filter -> cmd_vel (Twist)
/**/safety_filter:
  ros__parameters:
    method: pl_cbf
    model: unicycle
    model_params: {v_max: 1.0, v_min: -0.3, omega_max: 1.5}   # m/s, m/s, rad/s: the base's command limits
    library_file: unicycle_library.yaml
    horizon: 2.0            # s
    dt: 0.05                # s
    integrator: rk4
    alpha: 2.0
    cbf_condition: sampled
    qp_backend: closed_form
    robot_radius: 0.35      # m: footprint radius + margin
    max_obstacles: 16
    fallback_command: [0.0, 0.0]
    executor: lean
