"""Policy library and YAML configuration validation: every error names the offending key."""
import copy

import jax.numpy as jnp
import numpy as np
import pytest
import yaml

import plcbf_ros.policies  # noqa: F401  (registers every policy type)
from plcbf_ros.core import registry as policies
from plcbf_ros.config import ConfigError, build_filter, load_filter
from plcbf_ros.models import make_model
from plcbf_ros.models.double_integrator import double_integrator
from plcbf_ros.policies.double_integrator import di_go_to_goal, di_stop
from plcbf_ros.core.registry import PolicyContext, PolicyType, build_library
from plcbf_ros.core.snapshot import make_snapshot

LIB = [
    {"name": "nominal", "type": "nominal"},
    {"name": "goal", "type": "go_to_goal", "params": {"goal": [1.0, 2.0], "kp": 0.3}},
    {"name": "stop", "type": "stop", "params": {"v_eps": 0.1}},
    {"name": "up", "type": "constant_input", "params": {"u": [0.0, 0.5]}, "alpha": 3.0},
]
BASE = {"model": "double_integrator", "model_params": {"a_max": 0.5}, "library": LIB, "horizon": 2.0, "dt": 0.05}


def cfg_with(**changes):
    cfg = copy.deepcopy(BASE)
    for k, v in changes.items():
        if v is KeyError:
            cfg.pop(k, None)
        else:
            cfg[k] = v
    return cfg


def lib_with(index, entry):
    lib = copy.deepcopy(LIB)
    lib[index] = entry
    return lib


@pytest.fixture
def foreign_policy(monkeypatch):
    """A policy type registered for another model only (removed again after the test)."""
    monkeypatch.setitem(policies.POLICY_TYPES, "car_only",
                        PolicyType(lambda x, k, p, ctx: ctx.u_nom, {}, ("kinematic_bicycle",), {}))


CONFIG_ERRORS = [
    ("unknown_type", cfg_with(library=lib_with(1, {"name": "goal", "type": "teleport"})), "library[1].type"),
    ("missing_param", cfg_with(library=lib_with(1, {"name": "goal", "type": "go_to_goal", "params": {"kp": 1.0}})),
     "library[1].params.goal"),
    ("extra_param", cfg_with(library=lib_with(2, {"name": "stop", "type": "stop",
                                                  "params": {"v_eps": 0.1, "gain": 2.0}})),
     "library[2].params.gain"),
    ("wrong_shape_goal", cfg_with(library=lib_with(1, {"name": "goal", "type": "go_to_goal",
                                                       "params": {"goal": [1.0, 2.0, 3.0]}})),
     "library[1].params.goal"),
    ("wrong_shape_input", cfg_with(library=lib_with(3, {"name": "up", "type": "constant_input",
                                                        "params": {"u": [0.5]}})),
     "library[3].params.u"),
    ("non_numeric", cfg_with(library=lib_with(2, {"name": "stop", "type": "stop", "params": {"v_eps": "fast"}})),
     "library[2].params.v_eps"),
    ("non_finite", cfg_with(library=lib_with(2, {"name": "stop", "type": "stop", "params": {"v_eps": float("nan")}})),
     "library[2].params.v_eps"),
    ("duplicate_name", cfg_with(library=lib_with(2, {"name": "goal", "type": "stop"})), "library[2].name"),
    ("missing_type", cfg_with(library=lib_with(0, {"name": "nominal"})), "library[0].type"),
    ("missing_name", cfg_with(library=lib_with(0, {"type": "nominal"})), "library[0].name"),
    ("entry_unknown_key", cfg_with(library=lib_with(0, {"name": "n", "type": "nominal", "weight": 1})), "library[0]"),
    ("policy_alpha_zero", cfg_with(library=lib_with(3, dict(LIB[3], alpha=0.0))), "library[3].alpha"),
    ("policy_alpha_negative", cfg_with(library=lib_with(3, dict(LIB[3], alpha=-1.0))), "library[3].alpha"),
    ("empty_library", cfg_with(library=[]), "library"),
    ("alpha_zero", cfg_with(alpha=0.0), "alpha"),
    ("alpha_negative", cfg_with(alpha=-2.0), "alpha"),
    ("unknown_top_level", cfg_with(horizon_s=3.0), "horizon_s"),
    ("unknown_model", cfg_with(model="unicycle"), "model"),
    ("missing_model", cfg_with(model=KeyError), "model"),
    ("bad_model_param", cfg_with(model_params={"v_max": 1.0}), "model"),
    ("a_max_zero", cfg_with(model_params={"a_max": 0.0}), "a_max"),
    ("unknown_integrator", cfg_with(integrator="rk45"), "integrator"),
    ("horizon_below_dt", cfg_with(horizon=0.01, dt=0.05), "horizon"),
    ("dt_zero", cfg_with(dt=0.0), "dt"),
    ("dt_not_number", cfg_with(dt="fast"), "dt"),
    ("unknown_backend", cfg_with(qp_backend="cvxpy"), "qp_backend"),
    ("max_obstacles_zero", cfg_with(max_obstacles=0), "max_obstacles"),
    ("max_obstacles_float", cfg_with(max_obstacles=2.5), "max_obstacles"),
    ("negative_radius", cfg_with(robot_radius=-0.1), "robot_radius"),
    ("halfplanes_not_quadruples", cfg_with(halfplanes=[0.0, 1.0, 0.0]), "halfplanes"),
    ("fallback_wrong_length", cfg_with(fallback_command=[0.0, 0.0, 0.0]), "fallback_command"),
    ("state_lower_wrong_length", cfg_with(state_lower=[0.0]), "state_lower"),
    ("no_library", cfg_with(library=KeyError), "library_file"),
    ("missing_library_file", cfg_with(library=KeyError, library_file="no_such_library_123.yaml"), "library_file"),
]


@pytest.mark.parametrize("label,cfg,key", CONFIG_ERRORS, ids=[c[0] for c in CONFIG_ERRORS])
def test_config_errors_name_the_key(label, cfg, key):
    with pytest.raises(ConfigError) as exc:
        build_filter(cfg)
    assert isinstance(exc.value, ValueError)
    assert key in str(exc.value), str(exc.value)


def test_policy_type_not_applicable_to_model(foreign_policy):
    cfg = cfg_with(library=lib_with(2, {"name": "steer", "type": "car_only"}))
    with pytest.raises(ConfigError, match=r"library\[2\]\.type.*does not apply to model 'double_integrator'"):
        build_filter(cfg)


def test_build_library_raises_plain_value_error():
    model = double_integrator()
    with pytest.raises(ValueError, match=r"pol\[0\]\.params\.goal"):
        build_library([{"name": "g", "type": "go_to_goal", "params": {"goal": [0.0]}}], model, key="pol")
    with pytest.raises(ValueError, match="model"):
        make_model("nope")


def test_yaml_files(tmp_path, di_config_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("safety_filter:\n  ros__parameters:\n    model: [double_integrator\n    dt: 0.05\n")
    with pytest.raises(ConfigError, match="malformed YAML") as exc:
        load_filter(bad)
    assert str(bad) in str(exc.value)
    # malformed library file referenced from a valid config
    (tmp_path / "lib.yaml").write_text("policies:\n  - {name: stop, type: stop\n")
    good = yaml.safe_load(di_config_path.read_text())
    good["/**/safety_filter"]["ros__parameters"]["library_file"] = "lib.yaml"
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump(good))
    with pytest.raises(ConfigError, match="library_file"):
        load_filter(cfg_file)
    # library file without a 'policies:' list
    (tmp_path / "lib.yaml").write_text("fallbacks: []\n")
    with pytest.raises(ConfigError, match="library_file"):
        load_filter(cfg_file)
    # missing library file
    good["/**/safety_filter"]["ros__parameters"]["library_file"] = "missing_lib_42.yaml"
    cfg_file.write_text(yaml.safe_dump(good))
    with pytest.raises(ConfigError, match="library_file.*missing_lib_42.yaml"):
        load_filter(cfg_file)
    # missing config file, and a config without the node block
    with pytest.raises(ConfigError):
        load_filter(tmp_path / "does_not_exist.yaml")
    (tmp_path / "other.yaml").write_text("other_node:\n  ros__parameters: {}\n")
    with pytest.raises(ConfigError, match="safety_filter"):
        load_filter(tmp_path / "other.yaml")
    # unknown key inside the node block
    good["/**/safety_filter"]["ros__parameters"]["library_file"] = "double_integrator_library.yaml"
    good["/**/safety_filter"]["ros__parameters"]["horizn"] = 3.0
    cfg_file.write_text(yaml.safe_dump(good))
    with pytest.raises(ConfigError, match="horizn"):
        load_filter(cfg_file, overrides={"library_file": str(di_config_path.parent / "double_integrator_library.yaml")})


def test_valid_config_builds_expected_spec(di_filter, di_shipped):
    assert di_shipped.spec.cbf_condition == "sampled" and di_shipped.spec.gradient == "lie"
    spec = di_filter.spec
    assert di_filter.policy_names == ("nominal", "stop", "up", "down")
    assert spec.horizon_steps == 100 and spec.dt == 0.05 and spec.integrator == "rk4"
    assert spec.max_obstacles == 8 and spec.qp_backend == "closed_form"
    assert float(di_filter.params.constraints.robot_radius) == 0.55
    np.testing.assert_array_equal(di_filter.params.u_min, [-0.5, -0.5])
    np.testing.assert_array_equal(di_filter.params.u_max, [0.5, 0.5])
    np.testing.assert_array_equal(di_filter.params.alphas, [1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(di_filter.params.fallback_u, [0.0, 0.0])


def test_library_names_types_alphas():
    model = double_integrator(0.5)
    entries = [LIB[3], LIB[0], {"name": "down", "type": "constant_input", "params": {"u": [0.0, -0.5]}}, LIB[2], LIB[1]]
    lib = build_library(entries, model, default_alpha=0.7)
    assert lib.names == ("up", "nominal", "down", "stop", "goal")
    assert lib.types == ("constant_input", "nominal", "constant_input", "stop", "go_to_goal")
    assert len(lib) == 5 and lib.index("stop") == 3
    np.testing.assert_array_equal(lib.alphas, [3.0, 0.7, 0.7, 0.7, 0.7])          # per-policy alpha overrides
    assert sorted(np.asarray(lib.order).tolist()) == [0, 1, 2, 3, 4]


def test_policy_functions_values():
    lo, hi = jnp.array([-0.5, -0.5]), jnp.array([0.5, 0.5])
    plan = jnp.array([[0.1, 0.2], [0.3, 0.4], [0.0, 0.0]])
    ctx = PolicyContext(lo, hi, jnp.array([0.1, 0.2]), plan, jnp.asarray(2))
    x = jnp.array([1.0, -1.0, 0.05, -0.3])
    # stop: -a_max clip(v / v_eps)
    u = di_stop(x, 0, {"v_eps": jnp.asarray(0.1)}, ctx)
    np.testing.assert_allclose(u, [-0.25, 0.5], atol=1e-15)
    # nominal: plan rows, holding the last valid row past plan_len
    for k, expect in ((0, [0.1, 0.2]), (1, [0.3, 0.4]), (2, [0.3, 0.4]), (50, [0.3, 0.4])):
        np.testing.assert_array_equal(policies.nominal_plan(x, jnp.asarray(k), {}, ctx), expect)
    # go_to_goal: kp (goal - p) - kd v (unclipped here; the rollout clips)
    u = di_go_to_goal(x, 0, {"goal": jnp.array([2.0, 0.0]), "kp": jnp.asarray(0.5),
                                      "kd": jnp.asarray(2.0)}, ctx)
    np.testing.assert_allclose(u, [0.5 * 1.0 - 0.1, 0.5 * 1.0 + 0.6], atol=1e-15)


def test_snapshot_padding_and_nearest_selection():
    obs = np.array([[10.0, 0, 0, 0, 0, 0, 1.0], [1.0, 0, 0, 0, 0, 0, 0.5], [0.0, 5, 0, 0, 0, 0, 4.5],
                    [-3.0, 0, 0, 0, 0, 0, 0.1]])
    s = make_snapshot(obs, max_obstacles=2, reference_position=[0.0, 0.0])
    # surface distances: 9, 0.5, 0.5, 2.9 -> rows 1 and 2 (stable order)
    np.testing.assert_array_equal(s.obstacles, obs[[1, 2]])
    assert s.obstacle_mask.tolist() == [True, True]
    s = make_snapshot(obs[:1], friction=0.4, max_obstacles=3)
    assert s.obstacles.shape == (3, 7) and s.obstacle_mask.tolist() == [True, False, False]
    assert float(s.friction) == 0.4
    with pytest.raises(ValueError, match="obstacles"):
        make_snapshot(np.zeros((2, 6)))


@pytest.mark.parametrize("typo, meant", [("nominal_timout", "nominal_timeout"), ("backup_polcy", "backup_policy"),
                                         ("horizn", "horizon")])
def test_unknown_parameter_suggests_the_nearest_name(typo, meant, di_config_path):
    with pytest.raises(ConfigError, match=rf"^{typo}: unknown parameter; did you mean '{meant}'\?"):
        load_filter(di_config_path, overrides={typo: 1.0})


def test_unknown_parameter_far_from_every_name_has_no_suggestion(di_config_path):
    with pytest.raises(ConfigError, match=r"^zzzz: unknown parameter \(filter parameters: ") as exc:
        load_filter(di_config_path, overrides={"zzzz": 1.0})
    assert "method parameters" in str(exc.value) and "gatekeeper_candidates" in str(exc.value)


def test_unknown_policy_type_names_the_policy_and_lists_only_this_models_types():
    cfg = cfg_with(library=lib_with(2, {"name": "up", "type": "upward"}))
    with pytest.raises(ConfigError, match=r"library\[2\]\.type: unknown policy type 'upward' of policy 'up' "
                                          r"\(types for model 'double_integrator': \[") as exc:
        build_filter(cfg)
    msg = str(exc.value)
    assert "'stop'" in msg and "'constant_input'" in msg
    assert "'heading'" not in msg and "'lane_change'" not in msg      # quadrotor and vehicle types are not listed
