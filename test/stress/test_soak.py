"""test/stress/soak.py: the core filter step and the node over ROS over long runs (memory, recompilation,
missed commands).

The default suite runs a 3000-step core soak (the step must not recompile once warm, whatever the
obstacle count); ``pytest -m stress`` runs the sizes of docs/benchmarks.md: 10^6 core steps and 10 minutes
of the node over ROS at 100 Hz.
"""
import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DI = str(REPO / "config" / "double_integrator.yaml")

_spec = importlib.util.spec_from_file_location("soak_stress", REPO / "test" / "stress" / "soak.py")
soak = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(soak)


def test_verdicts_name_each_failure():
    ok = {"rss_growth_pct": 1.9, "recompiled_after_warmup": False}
    assert soak.core_failures(ok) == []
    assert len(soak.core_failures(dict(ok, rss_growth_pct=-2.5))) == 1
    assert "recompiled" in soak.core_failures(dict(ok, recompiled_after_warmup=True))[0]
    ros = {"missed": 0, "rss_growth_pct": 0.5}
    assert soak.ros_failures(ros) == []
    assert "3 nominal" in soak.ros_failures(dict(ros, missed=3))[0]


def test_core_soak_3000_steps_keeps_one_compiled_step():
    res = soak.core_soak(DI, steps=3000, window=1000, warmup=1000, seed=1)
    assert res["core_steps"] == 3000
    assert not res["recompiled_after_warmup"]
    assert res["p99_drift"] > 0


@pytest.mark.stress
def test_core_soak_one_million_steps():
    res = soak.core_soak(DI, steps=1_000_000, window=50_000, warmup=10_000, seed=0)
    assert soak.core_failures(res) == []


@pytest.mark.stress
def test_ros_soak_ten_minutes_at_100_hz(ros_isolation):
    res = soak.ros_soak(DI, minutes=10.0, rate=100.0, seed=0)
    assert res["sent"] > 0.9 * 10 * 60 * 100
    assert soak.ros_failures(res) == []
