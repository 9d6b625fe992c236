"""Helpers for users' own tests: replay a recorded bag through the core filter and compare.

>>> from plcbf_ros.testing import replay_bag
>>> def test_my_run_replays():
...     report = replay_bag("test/data/my_run.mcap", tol=1e-9)
...     assert report.passed, report.summary()

``replay_bag`` rebuilds the filter from the parameters ``plcbf-launch`` recorded in the bag (or
``params``, a safety_filter parameters file), feeds it the recorded state, obstacles, friction and
nominal plan/path in log-time order, and compares every command the node answered with status ok
(from its /diagnostics) with the replayed one. The :class:`~plcbf_ros.replay.offline.Report` gives
``compared``, ``max_abs_error`` (max |du| over inputs and commands), ``policy_mismatches``,
``missing_outputs``, ``unmatched_nominal``, ``differences`` (one entry per differing command) and
``passed``; ``summary()`` is a readable diff. Errors (unreadable bag, missing topics, topics of other
types, parameters that do not fit the bag) raise ReplayError, BagError or ConfigError.

``replay_bag_ros`` plays the same bag into a live safety_filter node over ROS instead (by default one it
spawns with the recorded parameters, sim time from the bag's /clock, each nominal waiting for its
answer) and returns a :class:`~plcbf_ros.replay.over_ros.RosReport`: the same fields, plus what the
node did with the nominals it was sent (``sent_nominals``, ``answered``, ``dropped_by_node``,
``status_mismatches``, ...). The node runs on a private localhost DDS domain (``domain_id``).
"""
from __future__ import annotations

from .replay.offline import Difference, Report, ReplayError  # noqa: F401  (re-exported for users)

__all__ = ["replay_bag", "replay_bag_ros", "Report", "Difference", "ReplayError"]


def replay_bag(bag, params=None, tol: float = 1e-9, overrides=None, max_policy_mismatches: int = 0,
               max_missing: int = 0) -> Report:
    """Replay ``bag`` offline and compare with the node's recorded commands.

    tol: largest |du| per input that counts as identical (1e-9: the filter is deterministic float64
    code, so a replay on the same build reproduces the node bit for bit; the margin covers other CPUs'
    rounding). overrides: {parameter: value} replacing recorded (or ``params``) values, e.g.
    ``{"alpha": 2.0}`` to see which commands a parameter change would alter. The max_* arguments are
    the mismatches ``passed`` tolerates.
    """
    from .replay.offline import compare
    from .precision import enable_x64

    enable_x64()        # the filter (and the recorded node) run in float64
    return compare(bag, params, tol=tol, overrides=overrides, max_policy_mismatches=max_policy_mismatches,
                   max_missing=max_missing)


def replay_bag_ros(bag, params=None, tol: float = 1e-9, overrides=None, *, spawn: bool = True, clock: bool = True,
                   rate: float = 1.0, lockstep: bool = True, max_policy_mismatches: int = 0, max_missing: int = 0,
                   domain_id=None, **options):
    """Play ``bag`` into a safety_filter node over ROS and compare its answers with the recorded ones.

    spawn: start the node with the bag's parameters (``params``, ``overrides`` as in replay_bag); False: a
    node you started answers (on ROS_DOMAIN_ID, or ``domain_id``). clock: publish /clock from the bag (the
    node's timeouts follow the bag's time; a node you start needs use_sim_time: true). lockstep: each
    nominal waits for its answer before the replay plays on (False: strictly the recorded pace scaled by
    ``rate``; then a stalled machine shows as dropped or differing commands). tol: as replay_bag (the node
    runs the same float64 code; docs/replay.md). ``options``: ready_timeout, answer_timeout,
    log_dir, max_status_mismatches (plcbf_ros.replay.over_ros.replay_ros).
    """
    from .replay.over_ros import replay_ros

    return replay_ros(bag, params, tol=tol, overrides=overrides, spawn=spawn, rate=rate, clock=clock,
                      lockstep=lockstep, max_policy_mismatches=max_policy_mismatches, max_missing=max_missing,
                      domain_id=domain_id, **options)
