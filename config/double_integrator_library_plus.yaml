# The paper's double-integrator library (Sec. VI-A) plus two brake-and-swerve maneuvers:
# Pi = {pi_nom, pi_stop, pi_up, pi_down, pi_brake_up, pi_brake_down}. `plcbf-eval coverage` shows the
# kernel states the paper's four policies leave uncertified (heading at the disk too fast to stop, too
# close to swerve at full speed) and that these two cover them.
#   safety_filter --ros-args --params-file config/double_integrator.yaml -p library_file:=double_integrator_library_plus.yaml
policies:
  - name: nominal          # the received nominal command held over the horizon
    type: nominal
  - name: stop             # -a_max clip(v / v_eps) per axis until rest
    type: stop
    params: {v_eps: 0.1}
  - name: up               # saturated +y acceleration
    type: constant_input
    params: {u: [0.0, 0.5]}
  - name: down             # saturated -y acceleration
    type: constant_input
    params: {u: [0.0, -0.5]}
  - name: brake_up         # brake in x, saturated +y acceleration
    type: brake_and_swerve
    params: {u: [0.0, 0.5], v_eps: 0.1}
  - name: brake_down       # brake in x, saturated -y acceleration
    type: brake_and_swerve
    params: {u: [0.0, -0.5], v_eps: 0.1}
