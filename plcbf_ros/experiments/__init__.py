"""The paper's experiments and the closed-loop campaigns (no ROS transport): plcbf-eval.

  highway/     Table I and Fig. 2 (black ice), v_ref^max sweeps
  quadrotor/   Table II and Fig. 3 (warehouse), per-trial and batched Monte Carlo
  safe_sets/   Fig. 1: safe sets against the HJ viability kernel, library coverage
  campaign.py  process pools and Ray: resumable, fault-tolerant trial campaigns
  rows.py      table row names <-> method keys
  trials.py    per-trial accounting shared by the scenarios
  demo.py      plcbf-demo: the double-integrator closed loop through the core filter
  cli.py       plcbf-eval (``python -m plcbf_ros.experiments``)
"""
