"""PL-CBF with nothing certified: uncertified_selection 'latest_violation' (the policy whose rollout first
violates latest, ties by H_T, hysteresis) against 'largest_h', on constructed states with NumPy references."""
import numpy as np
import pytest

from plcbf_ros.config import build_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.methods.pl_cbf import PLCBFState, select_uncertified
from plcbf_ros.precision import enable_x64

enable_x64()

DT, T, R_ROB = 0.1, 2.0, 0.5
# right: x = +0.25 t^2 runs into a static disk at (1.6, 0) from t = 1.55 s, 0.4 m deep at T;
# left:  x = -0.25 t^2 is crossed at t = 1.9 s by a disk moving up at 10 m/s along x = -0.9 (1 m deep).
OBSTACLES = np.array([[1.6, 0.0, 0, 0.0, 0.0, 0, 0.5],
                      [-0.9, -19.0, 0, 0.0, 10.0, 0, 0.5]])


def cfg(**kw):
    base = dict(model="double_integrator", model_params={"a_max": 0.5},
                library=[{"name": "right", "type": "constant_input", "params": {"u": [0.5, 0.0]}},
                         {"name": "left", "type": "constant_input", "params": {"u": [-0.5, 0.0]}}],
                horizon=T, dt=DT, integrator="rk4", alpha=1.0, robot_radius=R_ROB, cbf_condition="sampled")
    base.update(kw)
    return base


def np_h_along(sign):
    """h at the samples k dt of the constant-input rollout from rest at the origin (NumPy, from the equations)."""
    t = np.arange(int(round(T / DT)) + 1) * DT
    p = np.stack([sign * 0.25 * t ** 2, 0 * t], axis=1)
    c = OBSTACLES[None, :, :2] + t[:, None, None] * OBSTACLES[None, :, 3:5]
    return np.min(np.linalg.norm(p[:, None] - c, axis=2) - OBSTACLES[None, :, 6] - R_ROB, axis=1)


def test_reference_case_is_what_it_claims():
    h_r, h_l = np_h_along(+1), np_h_along(-1)
    tv_r, tv_l = int(np.argmax(h_r <= 0)), int(np.argmax(h_l <= 0))
    assert (tv_r, tv_l) == (16, 19)                       # right violates first ...
    assert h_r.min() > h_l.min()                           # ... and has the larger H_T


def test_largest_h_picks_the_policy_that_violates_first():
    f = build_filter(cfg())
    _, info = f.step([0.0, 0.0, 0.0, 0.0], make_snapshot(OBSTACLES, 1.0, 4), [0.0, 0.0])
    assert np.allclose(info.H, [np_h_along(+1).min(), np_h_along(-1).min()], atol=1e-9)
    assert not info.safe.any()
    assert f.policy_names[int(info.selected)] == "right"


def test_latest_violation_picks_the_later_one():
    f = build_filter(cfg(uncertified_selection="latest_violation"))
    _, info = f.step([0.0, 0.0, 0.0, 0.0], make_snapshot(OBSTACLES, 1.0, 4), [0.0, 0.0])
    assert f.policy_names[int(info.selected)] == "left"
    assert int(f.state.previous) == int(info.selected)


@pytest.mark.parametrize("hysteresis,expected", [(0.5, "right"), (0.2, "left")])
def test_hysteresis_keeps_the_previous_choice(hysteresis, expected):
    """The previous choice 'right' violates 3 samples (0.3 s) before 'left': kept with a 0.5 s margin,
    left for 'left' with 0.2 s."""
    f = build_filter(cfg(uncertified_selection="latest_violation", uncertified_hysteresis=hysteresis))
    f.state = PLCBFState(np.int32(f.policy_names.index("right")))
    _, info = f.step([0.0, 0.0, 0.0, 0.0], make_snapshot(OBSTACLES, 1.0, 4), [0.0, 0.0])
    assert f.policy_names[int(info.selected)] == expected
    f.reset()                                             # no previous choice: the latest violation again
    _, info = f.step([0.0, 0.0, 0.0, 0.0], make_snapshot(OBSTACLES, 1.0, 4), [0.0, 0.0])
    assert f.policy_names[int(info.selected)] == "left"


def test_certified_steps_ignore_the_rule():
    f = build_filter(cfg(uncertified_selection="latest_violation", uncertified_hysteresis=1.0))
    far = OBSTACLES.copy()
    far[:, 0] += 50.0
    _, ref = build_filter(cfg()).step([0.0, 0.0, 0.0, 0.0], make_snapshot(far, 1.0, 4), [0.0, 0.0])
    other = 1 - int(ref.selected)
    f.state = PLCBFState(np.int32(other))
    _, info = f.step([0.0, 0.0, 0.0, 0.0], make_snapshot(far, 1.0, 4), [0.0, 0.0])
    assert info.safe.all() and int(info.selected) == int(ref.selected)     # the paper's rule (eq. 12)
    assert int(f.state.previous) == int(ref.selected)


def test_hysteresis_prevents_a_flip():
    """Two opposite maneuvers whose first violations cross by one sample from step to step: without
    hysteresis the choice flips every step, with a 2-sample margin it stays."""
    H = np.array([-0.3, -0.3])
    sequence = [np.array([10, 11]), np.array([11, 10]), np.array([10, 11]), np.array([11, 10])]

    def run(margin):
        prev, picks = -1, []
        for tv in sequence:
            prev = int(select_uncertified(tv, H, prev, margin))
            picks.append(prev)
        return picks

    assert run(0.0) == [1, 0, 1, 0]
    assert run(2.0) == [1, 1, 1, 1]
    # a clearly better policy still wins over the previous choice
    assert int(select_uncertified(np.array([4, 12]), H, 0, 2.0)) == 1
    # ties in the violation time: the larger H_T
    assert int(select_uncertified(np.array([9, 9]), np.array([-0.5, -0.2]), -1, 0.0)) == 1


def test_batched_step_carries_the_choice_like_the_host_filter():
    """methods.batch: the previous choice is carried per robot, the same as SafetyFilter.step in sequence."""
    import jax.numpy as jnp

    from plcbf_ros.methods.batch import batched_step

    f = build_filter(cfg(uncertified_selection="latest_violation", uncertified_hysteresis=0.5))
    snap = make_snapshot(OBSTACLES, 1.0, 4)
    X = np.array([[0.0, 0.0, 0.0, 0.0], [0.05, 0.0, 0.1, 0.0]])
    init, step = batched_step(f, snap)
    state = init(2)
    host = [build_filter(cfg(uncertified_selection="latest_violation", uncertified_hysteresis=0.5)) for _ in X]
    for _ in range(3):
        U, H, status, state = step(state, jnp.asarray(X), jnp.zeros((2, 2)))
        for b in range(2):
            u_b, info_b = host[b].step(X[b], snap, [0.0, 0.0])
            assert np.allclose(np.asarray(U)[b], u_b, atol=1e-10)
            assert int(np.asarray(state)[b]) == int(host[b].state.previous) == int(info_b.selected)
        X = X + 0.05 * np.concatenate([X[:, 2:], np.asarray(U)], axis=1)


# ------------------------------------------------------------------------------ held_largest_h
@pytest.mark.parametrize("hysteresis,expected", [(1.0, "left"), (0.3, "right")])
def test_held_largest_h_keeps_the_previous_choice_within_the_hysteresis(hysteresis, expected):
    """Previous choice 'left'; 'right' has the larger H_T by gap = H_right - H_left (NumPy, from the
    equations): kept with a hysteresis above the gap, overridden below it."""
    gap = np_h_along(+1).min() - np_h_along(-1).min()
    assert 0.3 < gap < 1.0                                # the two cases lie on either side of it
    f = build_filter(cfg(uncertified_selection="held_largest_h", uncertified_h_hysteresis=hysteresis))
    left = f.policy_names.index("left")
    _, info, st = f.step_with_state(PLCBFState(np.int32(left)), [0.0, 0.0, 0.0, 0.0],
                                    make_snapshot(OBSTACLES, 1.0, 4), [0.0, 0.0])
    assert not info.safe.any()
    assert f.policy_names[int(info.selected)] == expected and int(st.previous) == int(info.selected)


def test_held_largest_h_without_a_previous_choice_is_largest_h():
    f = build_filter(cfg(uncertified_selection="held_largest_h", uncertified_h_hysteresis=10.0))
    _, info = f.step([0.0, 0.0, 0.0, 0.0], make_snapshot(OBSTACLES, 1.0, 4), [0.0, 0.0])
    assert f.policy_names[int(info.selected)] == "right"      # the larger H_T (no previous choice after reset)
    assert int(f.state.previous) == int(info.selected)


def test_negative_h_hysteresis_is_refused():
    from plcbf_ros.parameters import ConfigError

    with pytest.raises(ConfigError, match="uncertified_h_hysteresis"):
        build_filter(cfg(uncertified_selection="held_largest_h", uncertified_h_hysteresis=-0.1))
