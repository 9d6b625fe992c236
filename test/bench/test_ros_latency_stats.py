"""The statistics of bench/ros_latency.py (block order, bootstrap interval, pooling): synthetic data only.

The benchmark itself is run by hand (`make bench`); these tests pin what its numbers mean.
"""
import importlib.util
import types
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[2] / "bench" / "ros_latency.py"
_spec = importlib.util.spec_from_file_location("ros_latency_bench", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_blocks_alternate_abba_for_two_targets_and_rotate_for_three():
    two = [bench._order(c, ["relay", "filter"]) for c in range(4)]
    assert two == [["relay", "filter"], ["filter", "relay"], ["relay", "filter"], ["filter", "relay"]]
    three = [bench._order(c, ["a", "b", "c"]) for c in range(3)]
    assert [o[0] for o in three] == ["a", "b", "c"]
    assert all(sorted(o) == ["a", "b", "c"] for o in three)


def test_bootstrap_interval_brackets_the_true_ratio():
    rng = np.random.default_rng(1)
    den = [rng.exponential(1.0, 50) for _ in range(40)]
    num = [2.0 * rng.exponential(1.0, 50) for _ in range(40)]
    lo, hi = bench._bootstrap_ratio(num, den, reps=400)
    assert lo < 2.0 < hi
    assert 1.4 < lo and hi < 2.8
    same_lo, same_hi = bench._bootstrap_ratio(den, den, reps=50)
    assert same_lo == same_hi == 1.0


def _target(blocks, got):
    return types.SimpleNamespace(blocks=blocks, got=got)


def test_summary_pools_blocks_subtracts_the_solve_time_and_counts_missed():
    # relay: e2e 1 ms for every command; filter: e2e 3 ms, solve 2 ms -> overhead 1 ms; one filter reply lost.
    relay_blocks = [{("r", b, i): 10.0 * b + i for i in range(100)} for b in range(4)]
    relay_got = {k: t + 1e-3 for blk in relay_blocks for k, t in blk.items()}
    filt_blocks = [{("f", b, i): 10.0 * b + i for i in range(100)} for b in range(4)]
    filt_got = {k: t + 3e-3 for blk in filt_blocks for k, t in blk.items()}
    del filt_got[("f", 2, 7)]
    diag = {k: (2.0, 2.25) for blk in filt_blocks for k in blk}
    args = types.SimpleNamespace(rate=100.0, block=100, block_warmup=0, filter_args="", relay_args="",
                                 realtime_priority=0, control_compute_ms=0.0)
    res = bench.summarise({"relay": _target(relay_blocks, relay_got), "filter": _target(filt_blocks, filt_got)},
                          diag, args)
    assert res["missed"] == 1 and res["relay_missed"] == 0
    assert res["count"] == 399 and res["relay_count"] == 400
    assert res["p99_ms"] == pytest.approx(3.0, abs=1e-6)
    assert res["overhead_p99_ms"] == pytest.approx(1.0, abs=1e-6)
    assert res["node_extra_p50_ms"] == pytest.approx(0.25, abs=1e-9)
    assert res["overhead_ratio"] == pytest.approx(1.0, abs=1e-3)
    assert res["overhead_ratio_ci90"] == [1.0, 1.0]
