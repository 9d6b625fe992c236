"""The shared maths of every safety-filter method (ROS-free, no filter composition here).

  constraints.py  the constraint set h(x) >= 0 of a snapshot (obstacle disks, boxes, half-planes)
  registry.py     the policy registry and the library Pi (paper eq. 8); concrete policies: plcbf_ros.policies
  rollout.py      vmapped closed-loop rollouts over the horizon and H_T = min_k h (paper eq. 9-10)
  qp.py           the CBF-QP (paper eq. 13)
  volume.py       the admissible-input volume used to pick the least invasive policy (Alg. 1)
  snapshot.py     the perception snapshot (obstacles, friction) a step is computed on
  status.py       status codes of a step
  predict.py      the state predicted forward from the commands already sent

Filters are built by plcbf_ros.config (``load_filter``); the methods live in plcbf_ros.methods.
"""
