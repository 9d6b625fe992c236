# Policies of the single-fallback baselines on the warehouse quadrotor (paper Table II: every one uses
# the same retrace fallback). The methods pick them by name: backup_policy: retrace (pcbf, mps,
# gatekeeper, backup_cbf) and nominal_policy: nominal (gatekeeper's nominal phase).
policies:
  - name: retrace
    type: retrace
    params: {speed: 2.8, kp_v: 6.0, threshold: 1.0}
  - name: nominal
    type: waypoint              # the waypoint nominal, as in quadrotor_library.yaml
    params: {v_max: 3.5, kp_v: 7.0, k_lat: 1.2, v_lat_max: 2.5}
