# Policy library of the warehouse quadrotor (paper Sec. VI-C): P evasive headings uniformly spaced on
# [0, 2 pi) (the first along +x) plus the waypoint nominal, |Pi| = P + 1 (paper Table II).
# `count` expands the heading entry into heading_00 .. heading_<P-1>; library_count overrides it.
policies:
  - name: heading
    type: heading
    count: 64
    params: {speed: 3.0, kp_v: 7.0}
  - name: nominal
    type: waypoint              # tracks the segment of nominal_path toward its last waypoint
    params: {v_max: 3.5, kp_v: 7.0, k_lat: 1.2, v_lat_max: 2.5}
