# Policy library for the highway with black ice (paper Sec. VI-B):
# Pi = {pi_stop, pi_left, pi_right, pi_nom}; per-policy alpha as in the research code
# (lane change and nominal 5.0, stop 0.5). Lane targets are absolute lane centres (y = +4 left,
# y = -4 right of the centre lane the car starts in).
policies:
  - name: stop
    type: brake
    alpha: 0.5
    params: {tau_brake: -4000.0}
  - name: left
    type: lane_change
    alpha: 5.0
    params: {target_y: 4.0}
  - name: right
    type: lane_change
    alpha: 5.0
    params: {target_y: -4.0}
  - name: nominal
    type: plan_or_lane_keep     # the MPCC's plan (nominal_plan); lane keeping at v_ref without one
    alpha: 5.0
    params: {v_ref: 10.0, hold_last: 1.0}
