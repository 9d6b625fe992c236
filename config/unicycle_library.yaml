# Policy library for a Twist-commanded mobile base (kinematic unicycle, models/unicycle.py).
policies:
  - name: nominal          # the received nominal command (v, omega) held over the horizon
    type: nominal
  - name: stop             # halt
    type: stop
  - name: left             # slow arc to the left
    type: arc
    params: {v: 0.3, omega: 1.0}
  - name: right            # slow arc to the right
    type: arc
    params: {v: 0.3, omega: -1.0}
