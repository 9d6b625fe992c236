"""plcbf-launch: the scenario's nodes as processes (simulator, nominal planner, safety filter), a recorder, the report.

  cli.py       the launcher (``plcbf-launch SCENARIO``, ``python -m plcbf_ros.launch``)
  children.py  child processes: start, readiness, failures, signals, stop order
  report.py    the run summary and command accounting
  run_plot.py  run.png
  metadata.py  the run-metadata record a bag carries so that it replays on its own
"""
