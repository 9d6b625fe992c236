# Policy library for the planar double integrator (paper Sec. VI-A):
# Pi = {pi_nom, pi_stop, pi_up, pi_down}. a_max = 0.5 m/s^2 comes from the model's input box.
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
