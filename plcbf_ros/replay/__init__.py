"""Replay of recorded runs: offline through the core filter, or into a live node over ROS.

  offline.py   the bag's inputs through the core filter, commands compared (Report, compare)
  over_ros.py  the bag's inputs played into a safety_filter node, its answers compared
  session.py   the ROS side of that: publishers, answer pairing, a spawned node
  golden.py    records the golden bags of the replay tests (plcbf-golden)
  cli.py       plcbf-replay (``python -m plcbf_ros.replay``)
"""
