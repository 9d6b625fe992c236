# Recommended policy library of the warehouse quadrotor (config/quadrotor.yaml's default; the paper's
# library is config/quadrotor_library.yaml): 70 maneuvers + the waypoint nominal, |Pi| = 71. Every
# velocity loop uses kp_v = 1.5 < kd_ang = 4, so the linear model's closed loop under each policy is
# stable (docs/scenarios.md; the paper's kp_v = 7 is not). One policy type (`maneuver`) for all but
# the nominal keeps the rollout to two vmapped groups. `count` expands an entry into
# <name>_00 .. <name>_<count-1>; library_count sets every entry's count.
policies:
  - name: fast                  # constant headings at 3 m/s, uniform on [0, 2 pi)
    type: maneuver
    count: 24
    params: {speed: 3.0}
  - name: mid                   # at 2 m/s, offset by half a step of `fast`
    type: maneuver
    count: 16
    params: {speed: 2.0, heading: 0.19634954084936207}
  - name: slow                  # at 1 m/s
    type: maneuver
    count: 8
    params: {speed: 1.0}
  - name: swerve                # 3 m/s for 1 s (20 steps), then brake to hover
    type: maneuver
    count: 16
    params: {speed: 3.0, switch_step: 20, speed2: 0.0}
  - name: retreat               # 3 m/s opposite the current velocity, turned by -60 .. +60 deg
    type: maneuver
    count: 5
    params: {speed: 3.0, reverse: 1, spread: 2.0943951023931953}
  - name: stop                  # brake to hover
    type: maneuver
    params: {speed: 0.0}
  - name: nominal               # the planner's waypoint law with stable gains (kp_v 1.5, k_lat 0.5)
    type: waypoint
    params: {v_max: 3.5, kp_v: 1.5, k_lat: 0.5, v_lat_max: 2.5}
