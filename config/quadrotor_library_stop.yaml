# The research code's library: P headings + stop + waypoint nominal (|Pi| = P + 2), the `+stop` variant.
policies:
  - name: heading
    type: heading
    count: 64
    params: {speed: 3.0, kp_v: 7.0}
  - name: stop
    type: stop
    params: {kp_v: 3.0}
  - name: nominal
    type: waypoint
    params: {v_max: 3.5, kp_v: 7.0, k_lat: 1.2, v_lat_max: 2.5}
