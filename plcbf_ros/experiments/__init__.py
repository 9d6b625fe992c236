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


class ExperimentError(Exception):
    """A failure below ``main()`` that plcbf-eval reports as its one-line message on stderr, exit status 1."""


class UsageError(ExperimentError, ValueError):
    """A bad command-line value (an unknown row, a malformed slice, a missing file, a slice off the HJ grid)."""


class CampaignError(ExperimentError, RuntimeError):
    """A campaign that cannot give its answer (e.g. trials of a v_ref sweep that failed to run)."""
