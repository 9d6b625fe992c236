"""plcbf-replay from the parameters recorded in the bag, and its one-line errors (exit code 2).

The bags are written here with the launcher's own metadata record (launch/metadata.py) and
commands computed by the filter built from the shipped params file; the replay rebuilds its filter
from the bag alone.
"""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest


from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.replay import cli as replay_cli  # noqa: E402
from plcbf_ros.launch.metadata import RUN_METADATA, run_metadata  # noqa: E402
from plcbf_ros.replay import offline as rp  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402
from plcbf_ros.ros.bag import BagWriter, read_metadata  # noqa: E402

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
STATE_NAMES = ["px", "py", "vx", "vy"]
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])

STATES = [np.array([-5.0, 0.2, 1.5, 0.0]), np.array([-4.0, 0.1, 1.2, 0.0]), np.array([-6.0, 3.0, 0.5, 0.1])]
NOMINALS = [np.array([0.5, 0.0]), np.array([0.3, 0.1]), np.array([0.1, -0.2])]


def _write_bag(path, di_shipped, metadata=None):
    """state, obstacles, nominal and the node's diagnostics (cmd = the shipped filter's answer) per step."""
    with BagWriter(path) as bag:
        if metadata is not None:
            bag.add_metadata(RUN_METADATA, metadata)
        t = 1000
        for x, u_nom in zip(STATES, NOMINALS):
            u, info = di_shipped.step(x, make_snapshot(OBSTACLE, 1.0, di_shipped.spec.max_obstacles), u_nom)
            diag = DiagnosticArray(status=[conv.diagnostic_status("safety_filter: PL-CBF safety filter", "/sf", 0,
                                                                  "ok", {"status_code": int(info.status),
                                                                         "nominal": u_nom, "cmd": np.asarray(u)})])
            for topic, msg in (("/state", conv.joint_state_from_state(x, STATE_NAMES, None)),
                               ("/obstacles", conv.obstacles_to_cloud(OBSTACLE, "map", None)),
                               ("/nominal_cmd", conv.command_to_msg(u_nom)), ("/diagnostics", diag)):
                bag.write_msg(topic, msg, t)
                t += 1


@pytest.fixture
def recorded_bag(tmp_path, di_shipped):
    # the params file and its library in a folder of their own, deleted before the replay: the bag stands alone
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    shutil.copy(DI_CONFIG, cfg / "params.yaml")
    shutil.copy(DI_CONFIG.parent / "double_integrator_library.yaml", cfg / "double_integrator_library.yaml")
    meta = run_metadata("double_integrator", cfg / "params.yaml", -1)
    bag = tmp_path / "run.mcap"
    _write_bag(bag, di_shipped, meta)
    shutil.rmtree(cfg)
    return bag


def test_metadata_records_the_parameters_with_the_library_inline(recorded_bag):
    meta = read_metadata(recorded_bag)[RUN_METADATA]
    assert meta["scenario"] == "double_integrator" and meta["model"] == "double_integrator"
    params = json.loads(meta["filter_parameters"])
    assert "library_file" not in params
    assert [p["name"] for p in params["library"]] == ["nominal", "stop", "up", "down"]
    assert params["horizon"] == 5.0 and params["robot_radius"] == 0.55


def test_replay_uses_the_recorded_parameters_by_default(recorded_bag, capsys):
    res = rp.replay(recorded_bag)
    assert res["compared"] == len(STATES) and res["matched"] == len(STATES), res
    assert "recorded in the bag" in res["parameters"]
    assert replay_cli.main([str(recorded_bag)]) == 0
    assert f"replayed {len(STATES)} commands: {len(STATES)} identical" in capsys.readouterr().out


def test_params_for_another_model_is_a_one_line_error(recorded_bag, capsys):
    assert replay_cli.main([str(recorded_bag), "--params", "highway.yaml"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("plcbf-replay: error: ")
    assert "model 'vehicle'" in err and "'double_integrator'" in err


def test_bag_without_parameters_and_state_mismatch_are_one_line_errors(tmp_path, di_shipped, capsys):
    bag = tmp_path / "old.mcap"
    _write_bag(bag, di_shipped)             # no metadata: an older plcbf-launch
    assert replay_cli.main([str(bag)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "records no filter parameters" in err and "--params" in err
    assert replay_cli.main([str(bag), "--params", "highway.yaml"]) == 2     # no metadata to compare: the /state names
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "/state does not fit" in err and "Traceback" not in err
    assert replay_cli.main([str(tmp_path / "missing.mcap")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_help_explains_every_argument(capsys):
    with pytest.raises(SystemExit) as exc:
        replay_cli.main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "an MCAP file written by plcbf-launch" in text
    assert "over those recorded in the bag (default: the recorded ones, written by plcbf-launch or by plcbf-record" in text
    assert "(default 1e-9)" in text and "Exit code 0" in text
