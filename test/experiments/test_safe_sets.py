"""Fig. 1 machinery: batched closed loops, single-policy certificates, the safe-sets and coverage commands.

References are independent: the host filters' own per-robot step for the batching, and NumPy
simulations of the policies written from their definitions (paper Sec. VI-A) for the certificates.
"""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.experiments import UsageError
from plcbf_ros.experiments.safe_sets import safe_sets as ss
from plcbf_ros.methods.batch import run_batch
from plcbf_ros.experiments.safe_sets import hj_kernel as hk
from plcbf_ros.experiments.safe_sets.coverage import certificates

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hj_reference_data as HJ_REF  # noqa: E402

R_OBS = 1.0
A_MAX = 0.5


def _setup(di_config_path, method, fallback):
    filt = ss.filter_for(di_config_path, method, fallback)
    radius = R_OBS + float(np.asarray(filt.params.constraints.robot_radius))
    return filt, ss.DIWorld(A_MAX, filt.spec.dt, radius), ss.obstacle_snapshot(filt, R_OBS)


@pytest.mark.parametrize("method,fallback", [("pl_cbf", "library"), ("mps", "up"), ("gatekeeper", "stop"),
                                             ("backup_cbf", "up")])
def test_batched_closed_loop_equals_the_host_step_robot_by_robot(di_config_path, method, fallback):
    filt, world, snap = _setup(di_config_path, method, fallback)
    starts = np.array([[-6.0, 0.0, 2.0, 0.0], [-4.0, 1.0, 2.0, 0.0], [-3.0, -2.5, 2.0, 0.0], [-8.0, 3.0, 2.0, 0.0]])
    nominal = ss.cruise_nominal((2.0, 0.0), A_MAX)
    steps = 25
    res = run_batch(filt, snap, starts, nominal, world.step, world.clearance, steps)
    for i, x in enumerate(starts):
        filt.reset()
        x = x.copy()
        for k in range(steps):
            u, info = filt.step(x, snap, nominal(x[None])[0])
            if k == 0:
                np.testing.assert_allclose(info.H, res.H0[i], rtol=1e-9, atol=1e-9)
            x = world.step(x[None], u[None])[0]
        np.testing.assert_allclose(x, res.states[i, -1], atol=1e-9)


def _policy_rollout_min_clearance(x0, policy, steps, dt, radius):
    """NumPy: exact ZOH rollout of a policy (u held per step) and its smallest clearance, t in [0, steps dt]."""
    x = np.array(x0, float)
    best = np.hypot(x[0], x[1]) - radius
    for _ in range(steps):
        u = np.clip(policy(x), -A_MAX, A_MAX)
        # sub-sample inside the step (a chord can cut a corner of the disk between samples)
        for s in np.linspace(0.25, 1.0, 4) * dt:
            p = x[0:2] + x[2:4] * s + 0.5 * u * s ** 2
            best = min(best, np.hypot(p[0], p[1]) - radius)
        x = np.concatenate([x[0:2] + x[2:4] * dt + 0.5 * u * dt ** 2, x[2:4] + u * dt])
    return best


POLICIES = {
    "stop": lambda x: -A_MAX * np.clip(x[2:4] / 0.1, -1, 1),
    "up": lambda x: np.array([0.0, A_MAX]),
}


@pytest.mark.parametrize("fallback", ["stop", "up"])
def test_single_policy_certificate_is_the_set_where_its_rollout_is_safe(di_config_path, fallback):
    filt, world, _ = _setup(di_config_path, "pcbf", fallback)
    grid = ss.SliceGrid(step=1.0)
    _, _, X = grid.states()
    free = world.clearance(X) > 0.05
    H = certificates(filt, grid, R_OBS)[:, 0]
    ref = np.array([_policy_rollout_min_clearance(x, POLICIES[fallback], filt.spec.horizon_steps, filt.spec.dt,
                                                  world.radius) for x in X])
    clear = free & (np.abs(ref) > 0.02)          # away from the boundary, where sampling can decide
    assert clear.sum() > 80
    np.testing.assert_array_equal(H[clear] > 0, ref[clear] > 0)
    # both kinds occur on the slice, so the comparison says something
    assert (ref[clear] > 0).any() and (ref[clear] <= 0).any()


def test_library_certifies_the_union_of_its_policies(di_config_path):
    grid = ss.SliceGrid(step=0.5)
    lib = certificates(ss.filter_for(di_config_path, "pl_cbf", "library"), grid, R_OBS)
    names = ss.filter_for(di_config_path, "pl_cbf", "library").policy_names
    union = np.zeros(len(lib), bool)
    for fb in ("stop", "up", "down", "nominal"):
        single = certificates(ss.filter_for(di_config_path, "pcbf", fb), grid, R_OBS)[:, 0]
        np.testing.assert_allclose(single, lib[:, names.index(fb)], rtol=1e-9, atol=1e-9)
        union |= single > 0
    np.testing.assert_array_equal(np.any(lib > 0, axis=1), union)
    assert union.mean() > np.mean(lib[:, names.index("stop")] > 0)     # the library adds states


def test_brake_and_swerve_policy_matches_its_definition(di_config_path):
    from plcbf_ros.config import load_filter

    filt = load_filter(di_config_path, overrides={"library_file": str(di_config_path.parent /
                                                                      "double_integrator_library_plus.yaml")})
    names = filt.policy_names
    for x in ([-5.0, 0.3, 2.0, 0.0], [-2.0, -1.0, 0.04, -0.3], [1.0, 2.0, -1.0, 0.5]):
        _, info = filt.step(np.array(x), filt.empty_snapshot(), np.zeros(2))
        brake = -A_MAX * np.clip(np.array(x[2:4]) / 0.1, -1, 1)
        np.testing.assert_allclose(info.u_policy[names.index("brake_up")], [brake[0], A_MAX])
        np.testing.assert_allclose(info.u_policy[names.index("brake_down")], [brake[0], -A_MAX])


def test_batched_methods_are_the_classes_with_the_hook():
    from plcbf_ros.methods.batch import batched_methods

    assert batched_methods() == ("pl_cbf", "pcbf", "mps", "gatekeeper", "backup_cbf")


def test_parse_slice():
    assert ss.parse_slice("vx=2,vy=0") == (2.0, 0.0)
    assert ss.parse_slice("vy=-1.5") == (0.0, -1.5)
    with pytest.raises(UsageError, match="vz=1"):
        ss.parse_slice("vz=1")
    with pytest.raises(UsageError, match="not a number"):
        ss.parse_slice("vx=fast")


def test_the_commands_kernel_file_is_what_compute_gives_here():
    """test/data/hj_kernel_15.npz, the kernel the commands' test reads (hj_reference_data.py), against a fresh
    solve of the same grid over the first half second: the values at the seeded nodes and the convergence
    record committed with it; the 8 s kernel starts from the same V(0) = h and has converged."""
    fresh = hk.compute(HJ_REF.SAFE_SETS_FIRST_SPEC)
    values, conv = HJ_REF.load_first(HJ_REF.SAFE_SETS_FIRST_FILE, HJ_REF.SAFE_SETS_FIRST_SPEC)
    assert (values > 0).any() and (values < 0).any()
    np.testing.assert_allclose(fresh.values[HJ_REF.sample_index(HJ_REF.SAFE_SETS_FIRST_SPEC)], values, rtol=0, atol=1e-4)
    for k in ("max_abs_change", "node_fraction"):
        np.testing.assert_allclose(fresh.convergence[k], conv[k], rtol=0, atol=1e-4)
    kernel = hk.load(HJ_REF.SAFE_SETS_KERNEL_FILE, HJ_REF.SAFE_SETS_SPEC)
    assert kernel.convergence["node_fraction"][0] == conv["node_fraction"][0]
    assert kernel.convergence["last_max_abs_change"] < 1e-2 < kernel.convergence["max_abs_change"][0]


def test_safe_sets_and_coverage_commands_on_a_tiny_grid(tmp_path, di_config_path, capsys):
    from plcbf_ros.experiments.cli import main

    common = ["--step", "2", "--hj-points", "15", "--kernel-cache", str(tmp_path / "hj"), "--params",
              str(di_config_path)]
    # the 15^4 kernel the commands ask for, committed (checked against a fresh solve above): read, not solved
    cached = hk.cache_path(HJ_REF.SAFE_SETS_SPEC, tmp_path / "hj")
    cached.parent.mkdir()
    shutil.copy(HJ_REF.SAFE_SETS_KERNEL_FILE, cached)
    assert main(["safe-sets", "--out", str(tmp_path / "fig"), "--steps", "20", "--methods", "mps", "pl_cbf"]
                + common) == 0
    assert f"hj_kernel: loaded {cached}" in capsys.readouterr().out
    for f in ("fig1.png", "fig1.md", "fig1.json"):
        assert (tmp_path / "fig" / f).stat().st_size > 0
    rows = json.loads((tmp_path / "fig" / "fig1.json").read_text())["rows"]
    assert set(rows) == {"mps:stop", "mps:up", "pl_cbf:library"}
    for r in rows.values():
        assert sum(r["outcomes"].values()) == r["starts"]
        assert 0 <= r["safe_share_of_kernel_pct"] <= r["collision_free_share_of_kernel_pct"] <= 100
    assert rows["pl_cbf:library"]["certified_share_of_kernel_pct"] >= rows["mps:up"]["certified_share_of_kernel_pct"]
    # the kernel slice is cached in the output folder and reused
    assert list((tmp_path / "fig").glob("kernel_slice_*.npz"))
    lib = str(di_config_path.parent / "double_integrator_library.yaml")
    plus = str(di_config_path.parent / "double_integrator_library_plus.yaml")
    assert main(["coverage", "--out", str(tmp_path / "cov"), "--libraries", lib, plus] + common) == 0
    cov = json.loads((tmp_path / "cov" / "coverage.json").read_text())["libraries"]
    a, b = cov["double_integrator_library"], cov["double_integrator_library_plus"]
    assert b["library_share_of_kernel_pct"] >= a["library_share_of_kernel_pct"]
    assert set(map(tuple, b["uncovered"])) <= set(map(tuple, a["uncovered"]))
    assert (tmp_path / "cov" / "coverage.png").stat().st_size > 0


def test_coverage_rejects_a_model_without_reference(tmp_path, capsys):
    from plcbf_ros.experiments.cli import main

    assert main(["coverage", "--params", "config/highway.yaml", "--out", str(tmp_path), "--step", "2"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("coverage: no reference kernel for model 'vehicle'") and err.count("\n") == 1
