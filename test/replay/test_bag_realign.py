"""The replay's input realignment: the node may answer a nominal with a state the recorder got after it.

Synthetic bags: the node's answers are computed here with the shipped double-integrator filter from a
known state, and the bag's message order is chosen, so what the replay must report is known.
"""
import shutil
from pathlib import Path

import numpy as np
import pytest


from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.launch.metadata import RUN_METADATA, run_metadata  # noqa: E402
from plcbf_ros.replay import offline as rp  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402
from plcbf_ros.ros.bag import BagWriter  # noqa: E402

CONFIG = Path(__file__).resolve().parents[2] / "config"
NAMES = ["px", "py", "vx", "vy"]
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_OLD, X_NEW = np.array([-5.0, 0.2, 1.5, 0.0]), np.array([-4.0, 0.1, 1.2, 0.0])   # both make it intervene
U_NOM = np.array([0.5, 0.0])


def _bag(tmp_path, filt, used_state, order, state_stamp=None):
    """``order``: the messages as the recorder logged them; the answer is computed from ``used_state``;
    ``state_stamp``: the header stamp the answer names for its state (None: none named)."""
    cfg = tmp_path / "cfg"
    cfg.mkdir(exist_ok=True)
    shutil.copy(CONFIG / "double_integrator.yaml", cfg / "params.yaml")
    shutil.copy(CONFIG / "double_integrator_library.yaml", cfg / "double_integrator_library.yaml")
    u, info = filt.step(used_state, make_snapshot(OBSTACLE, 1.0, filt.spec.max_obstacles), U_NOM)
    values = {"status_code": int(info.status), "nominal": U_NOM, "cmd": np.asarray(u),
              "selected_policy": filt.policy_names[int(info.selected)]}
    if state_stamp is not None:
        values["state_stamp"] = state_stamp
    msgs = {"old": ("/state", conv.joint_state_from_state(X_OLD, NAMES, None)),
            "new": ("/state", conv.joint_state_from_state(X_NEW, NAMES, None)),
            "nominal": ("/nominal_cmd", conv.command_to_msg(U_NOM)),
            "answer": ("/diagnostics", DiagnosticArray(status=[conv.diagnostic_status(
                "safety_filter: PL-CBF safety filter", "/sf", 0, "ok", values)]))}
    path = tmp_path / "run.mcap"
    with BagWriter(path) as bag:
        bag.add_metadata(RUN_METADATA, run_metadata("double_integrator", cfg / "params.yaml", -1))
        bag.write_msg("/obstacles", conv.obstacles_to_cloud(OBSTACLE, "map", None), 1)
        for t, name in enumerate(order, start=2):
            bag.write_msg(*msgs[name], t)
    return path, np.asarray(u)


def test_the_two_states_give_different_commands(di_shipped):
    snap = make_snapshot(OBSTACLE, 1.0, di_shipped.spec.max_obstacles)
    u_old, u_new = (np.asarray(di_shipped.step(x, snap, U_NOM)[0]) for x in (X_OLD, X_NEW))
    assert np.max(np.abs(u_old - U_NOM)) > 1e-3 and np.max(np.abs(u_old - u_new)) > 1e-3


def test_in_order_bag_needs_no_realignment(tmp_path, di_shipped):
    bag, _ = _bag(tmp_path, di_shipped, X_OLD, ["old", "nominal", "answer", "new"])
    report = rp.compare(bag)
    assert report.passed and report.compared == 1 and report.realigned == 0


def test_state_logged_after_the_nominal_is_realigned(tmp_path, di_shipped):
    """The node had the new state before the nominal; the recorder logged it after."""
    bag, _ = _bag(tmp_path, di_shipped, X_NEW, ["old", "nominal", "new", "answer"])
    report = rp.compare(bag)
    assert report.passed and report.compared == 1 and report.realigned == 1, report.summary()


def test_a_state_the_bag_never_had_is_a_difference(tmp_path, di_shipped):
    bag, u = _bag(tmp_path, di_shipped, np.array([-4.5, 0.3, 1.8, 0.0]), ["old", "nominal", "new", "answer"])
    report = rp.compare(bag)
    assert not report.passed and report.realigned == 0 and len(report.differences) == 1
    assert report.differences[0].recorded_cmd == pytest.approx(list(u))


def test_answer_logged_before_its_nominal_is_still_compared(tmp_path, di_shipped):
    """A busy recorder serves its subscriptions in its own order: the answer can be logged first."""
    bag, _ = _bag(tmp_path, di_shipped, X_OLD, ["old", "answer", "nominal", "new"])
    report = rp.compare(bag)
    assert report.passed and report.compared == 1 and report.unmatched_nominal == 0, report.summary()


@pytest.mark.parametrize("dropped_now,missing", [(1, 0), (0, 1)])
def test_a_nominal_the_node_reported_overtaken_is_not_missing(tmp_path, di_shipped, dropped_now, missing):
    """Three nominals; the node answers the first and the third, the third saying it passed over one
    (``nominal_dropped_now``, overload policy 'newest'): nothing is missing. Without that count the
    middle one is a missing output and the replay fails."""
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    shutil.copy(CONFIG / "double_integrator.yaml", cfg / "params.yaml")
    shutil.copy(CONFIG / "double_integrator_library.yaml", cfg / "double_integrator_library.yaml")
    snap = make_snapshot(OBSTACLE, 1.0, di_shipped.spec.max_obstacles)
    noms = [np.array([0.5, 0.0]), np.array([0.4, 0.0]), np.array([0.3, 0.0])]

    def answer(u_nom, dropped):
        u, info = di_shipped.step(X_OLD, snap, u_nom)
        values = {"status_code": int(info.status), "nominal": u_nom, "cmd": np.asarray(u),
                  "selected_policy": di_shipped.policy_names[int(info.selected)], "nominal_dropped_now": dropped}
        return DiagnosticArray(status=[conv.diagnostic_status("safety_filter: PL-CBF safety filter", "/sf", 0, "ok",
                                                              values)])

    path = tmp_path / "run.mcap"
    with BagWriter(path) as bag:
        bag.add_metadata(RUN_METADATA, run_metadata("double_integrator", cfg / "params.yaml", -1))
        bag.write_msg("/obstacles", conv.obstacles_to_cloud(OBSTACLE, "map", None), 1)
        bag.write_msg("/state", conv.joint_state_from_state(X_OLD, NAMES, None), 2)
        bag.write_msg("/nominal_cmd", conv.command_to_msg(noms[0]), 3)
        bag.write_msg("/diagnostics", answer(noms[0], 0), 4)
        bag.write_msg("/nominal_cmd", conv.command_to_msg(noms[1]), 5)
        bag.write_msg("/nominal_cmd", conv.command_to_msg(noms[2]), 6)
        bag.write_msg("/diagnostics", answer(noms[2], dropped_now), 7)
    report = rp.compare(path)
    assert report.compared == 2 and report.matched == 2
    assert report.missing_outputs == missing and report.dropped_by_node == dropped_now
    assert report.passed == (missing == 0), report.summary()


@pytest.mark.parametrize("named", [True, False])
def test_the_state_the_node_names_by_its_stamp_is_the_one_replayed(tmp_path, di_shipped, named):
    """Six states logged before the nominal; the node (long behind) answered with the first. Its
    /diagnostics name that state's header stamp (``state_stamp``), and the replay takes that message:
    identical. Without the stamp ('n/a') the first state lies beyond the realignment window (two back)
    and the command is a difference."""
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    shutil.copy(CONFIG / "double_integrator.yaml", cfg / "params.yaml")
    shutil.copy(CONFIG / "double_integrator_library.yaml", cfg / "double_integrator_library.yaml")
    snap = make_snapshot(OBSTACLE, 1.0, di_shipped.spec.max_obstacles)
    states = [X_OLD + np.array([0.15 * k, 0.0, 0.0, 0.0]) for k in range(6)]
    stamps_ns = [1_000_000_000 * (k + 1) + 250_000_000 for k in range(6)]
    u, info = di_shipped.step(states[0], snap, U_NOM)
    u_last = np.asarray(di_shipped.step(states[-1], snap, U_NOM)[0])
    assert np.max(np.abs(np.asarray(u) - u_last)) > 1e-6       # the states give different commands
    values = {"status_code": int(info.status), "nominal": U_NOM, "cmd": np.asarray(u),
              "selected_policy": di_shipped.policy_names[int(info.selected)],
              "state_stamp": stamps_ns[0] * 1e-9 if named else "n/a", "obstacles_stamp": 0.5 if named else "n/a"}
    path = tmp_path / "run.mcap"
    with BagWriter(path) as bag:
        bag.add_metadata(RUN_METADATA, run_metadata("double_integrator", cfg / "params.yaml", -1))
        bag.write_msg("/obstacles", conv.obstacles_to_cloud(OBSTACLE, "map", 500_000_000), 1)
        for k, (x, ns) in enumerate(zip(states, stamps_ns)):
            bag.write_msg("/state", conv.joint_state_from_state(x, NAMES, ns), 2 + k)
        bag.write_msg("/nominal_cmd", conv.command_to_msg(U_NOM), 10)
        bag.write_msg("/diagnostics", DiagnosticArray(status=[conv.diagnostic_status(
            "safety_filter: PL-CBF safety filter", "/sf", 0, "ok", values)]), 11)
    report = rp.compare(path)
    assert report.compared == 1
    assert report.passed == named and report.matched == int(named), report.summary()


def test_an_answer_made_from_a_state_the_bag_lacks_is_not_compared(tmp_path, di_shipped):
    """The node names a state stamp no /state message in the bag has (the recorder stopped before it got
    it): the answer is counted as made from inputs the bag lacks, not compared and not a difference."""
    bag, _ = _bag(tmp_path, di_shipped, X_NEW, ["old", "nominal", "answer"], state_stamp=7.5)
    report = rp.compare(bag)
    assert report.compared == 0 and report.inputs_not_recorded == 1 and not report.differences
    assert "1 made from inputs the bag lacks" in report.summary()
