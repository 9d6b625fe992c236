# A richer policy library for the highway with black ice (docs/highway_speed.md): the paper's four
# policies (config/highway_library.yaml, kept for the Table I rows) plus three two-stage swerves to each
# side (policy type swerve, policies/vehicle.py). Chosen on seed 0, layouts 0-9: a greedy cover of the
# escapes that the physical-limit brute force (plcbf-eval highway --physical-limit) finds from 12 m/s up
# to each layout's limit, made symmetric, then pruned to the swerves the closed loop selects at 16 m/s
# (the cover's in-lane kicks, a braking kick and the half-way soft change were selected in < 1 % of the
# steps). switch_step is in filter steps (0.05 s). Use it with
#   plcbf-eval highway --library config/highway_library_rich.yaml
# or library_file: highway_library_rich.yaml in the node's parameters.
policies:
  - {name: stop, type: brake, alpha: 0.5, params: {tau_brake: -4000.0}}
  - {name: left, type: swerve, alpha: 5.0, params: {target_y: 4.0}}      # = lane_change (the swerve's defaults:
  - {name: right, type: swerve, alpha: 5.0, params: {target_y: -4.0}}    # no torque, no switch); one type less
  - name: nominal
    type: plan_or_lane_keep
    alpha: 5.0
    params: {v_ref: 10.0, hold_last: 1.0}
  - name: left_soft_fast    # half way at up to 2 mu g for 0.5 s, then into the lane
    type: swerve
    alpha: 5.0
    params: {target_y: 2.0, a_frac: 2.0, switch_step: 10, target_y2: 4.0}
  - name: left_edge_kick    # a 0.5 s kick toward the road edge, then back toward the centre
    type: swerve
    alpha: 5.0
    params: {target_y: 4.5, switch_step: 10, target_y2: 0.0}
  - name: left_fast_then_brake    # into the lane at up to 2 mu g for 2 s, then brake
    type: swerve
    alpha: 5.0
    params: {target_y: 4.0, a_frac: 2.0, switch_step: 40, target_y2: 0.0, tau2: -4000.0}
  - name: right_soft_fast    # half way at up to 2 mu g for 0.5 s, then into the lane
    type: swerve
    alpha: 5.0
    params: {target_y: -2.0, a_frac: 2.0, switch_step: 10, target_y2: -4.0}
  - name: right_edge_kick    # a 0.5 s kick toward the road edge, then back toward the centre
    type: swerve
    alpha: 5.0
    params: {target_y: -4.5, switch_step: 10, target_y2: 0.0}
  - name: right_fast_then_brake    # into the lane at up to 2 mu g for 2 s, then brake
    type: swerve
    alpha: 5.0
    params: {target_y: -4.0, a_frac: 2.0, switch_step: 40, target_y2: 0.0, tau2: -4000.0}
