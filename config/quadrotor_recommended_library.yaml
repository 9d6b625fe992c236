# Recommended policy library of the warehouse quadrotor (config/quadrotor.yaml's default; the paper's
# library is config/quadrotor_library.yaml): 86 maneuvers + the waypoint nominal, |Pi| = 87.
# The maneuvers fly with an agile, stable attitude loop: k_ang = 25, kd_ang = 8 (the paper's 10 and 4)
# and kp_v = 3, so the linearised velocity loop v''' + kd_ang v'' + k_ang v' + k_ang kp_v v = 0 is
# stable (Routh-Hurwitz: kd_ang > kp_v; the paper's kp_v = 7 > kd_ang = 4 is not) and reaches a new
# heading in about 1 s instead of 2. The dynamic obstacles move at 3-4.5 m/s, so the library has
# headings faster than they are (4.5 m/s) beside 3 and 1.5 m/s, swerve-then-brake at 4 m/s and a 4 m/s
# retreat fan. One policy type (`maneuver`) for all but the nominal keeps the rollout to two vmapped
# groups. `count` expands an entry into <name>_00 .. <name>_<count-1>; library_count sets every
# entry's count. Measured against the previous library (kp_v 1.5 and the paper's attitude gains,
# speeds <= 3 m/s, 71 policies) in docs/reproduce.md (the recommended configuration).
policies:
  - name: fast                  # constant headings at 3 m/s, uniform on [0, 2 pi)
    type: maneuver
    count: 24
    params: {speed: 3.0, kp_v: 3.0, k_ang: 25.0, kd_ang: 8.0}
  - name: dash                  # at 4.5 m/s (as fast as the fastest obstacle), offset by half a step of `fast`
    type: maneuver
    count: 24
    params: {speed: 4.5, heading: 0.1308996938995747, kp_v: 3.0, k_ang: 25.0, kd_ang: 8.0}
  - name: slow                  # at 1.5 m/s, offset by half a step of a 16-heading circle
    type: maneuver
    count: 16
    params: {speed: 1.5, heading: 0.19634954084936207, kp_v: 3.0, k_ang: 25.0, kd_ang: 8.0}
  - name: swerve                # 4 m/s for 1 s (20 steps), then brake to hover
    type: maneuver
    count: 16
    params: {speed: 4.0, switch_step: 20, speed2: 0.0, kp_v: 3.0, k_ang: 25.0, kd_ang: 8.0}
  - name: retreat               # 4 m/s opposite the current velocity, turned by -60 .. +60 deg
    type: maneuver
    count: 5
    params: {speed: 4.0, reverse: 1, spread: 2.0943951023931953, kp_v: 3.0, k_ang: 25.0, kd_ang: 8.0}
  - name: stop                  # brake to hover
    type: maneuver
    params: {speed: 0.0, kp_v: 3.0, k_ang: 25.0, kd_ang: 8.0}
  - name: nominal               # the planner's waypoint law with stable gains (kp_v 1.5, k_lat 0.5)
    type: waypoint
    params: {v_max: 3.5, kp_v: 1.5, k_lat: 0.5, v_lat_max: 2.5}
