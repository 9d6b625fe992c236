# Single-policy baseline (PCBF, paper Table II): retrace toward the previous waypoint of nominal_path,
# stepping back one waypoint when within 1 m.
policies:
  - name: retrace
    type: retrace
    params: {speed: 2.8, kp_v: 6.0, threshold: 1.0}
