"""The parameter table (plcbf_ros/parameters.py): the docs table is generated from it, the key tables of
config.py and the node are views of it, each key's check follows its entry, and keys of another method
are accepted at their default only."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

from plcbf_ros import parameters, runtime
from plcbf_ros.config import FILTER_KEYS, NODE_ONLY_KEYS, ConfigError, load_filter
from plcbf_ros.parameters import SCHEMA, check

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs" / "node.md"
CONFIG = REPO / "config" / "double_integrator.yaml"


def docs_rows() -> list:
    """Parameter names of docs/node.md's table, read with a regex of its own (first cell, in backticks)."""
    block = DOCS.read_text().split("<!-- parameters:begin -->")[1].split("<!-- parameters:end -->")[0]
    return [m.group(1) for m in re.finditer(r"^\| `([^`]+)` \|", block, re.M)]


def test_docs_table_is_the_generated_one():
    assert parameters.docs_table(DOCS.read_text()) == parameters.markdown_table(), \
        "docs/node.md is out of date: run python -m plcbf_ros.parameters --write-docs"


def test_docs_has_one_row_per_parameter_and_no_other():
    rows = docs_rows()
    assert len(rows) == len(set(rows))
    assert set(rows) == set(SCHEMA), (sorted(set(SCHEMA) - set(rows)), sorted(set(rows) - set(SCHEMA)))


def test_markdown_command_prints_the_table():
    out = subprocess.run([sys.executable, "-m", "plcbf_ros.parameters", "--markdown"], cwd=REPO,
                         capture_output=True, text=True, timeout=120, check=True).stdout
    assert out == parameters.markdown_table()


def test_key_tables_are_views_of_the_schema():
    from plcbf_ros.nodes.safety_filter_body import LIVE_KEYS, NODE_DEFAULTS

    assert set(FILTER_KEYS) == {n for n, p in SCHEMA.items() if p.kind == "filter"}
    assert NODE_ONLY_KEYS == {n for n, p in SCHEMA.items() if p.kind == "node"}
    assert NODE_DEFAULTS == {n: p.default for n, p in SCHEMA.items() if p.kind == "node" and p.declared == "node"}
    assert set(LIVE_KEYS) == {n for n, p in SCHEMA.items() if p.live}
    # the method keys are those of the methods' own table, with its types and defaults
    from plcbf_ros.methods import METHOD_OPTIONS
    for method, options in METHOD_OPTIONS.items():
        for key, (typ, default, _) in options.items():
            assert (SCHEMA[key].type, SCHEMA[key].default, SCHEMA[key].methods) == (typ, default, (method,))


def test_node_choices_equal_the_runtime_ones():
    assert parameters.MODES == runtime.MODES and parameters.FALLBACK_MODES == runtime.FALLBACK_MODES
    assert parameters.STALE_STATE_RULES == runtime.STALE_STATE_RULES


def test_every_entry_is_complete():
    for name, p in SCHEMA.items():
        assert p.description and p.kind in ("filter", "method", "node"), name
        assert p.declared in ("node", "dotted", "rclpy", "python"), name
        assert p.default is None or p.type is float and isinstance(p.default, float) or \
            isinstance(p.default, p.type), (name, p.default)
        if p.default is not None:
            assert check(name, p.default) == p.default, name          # every default passes its own check
        assert not (p.choices and p.has_range), name


@pytest.mark.parametrize("name, good, bad", [
    ("alpha", [1, 1e-9, 50.0], [0.0, -1.0, True, "1", float("nan"), float("inf")]),
    ("robot_radius", [0, 0.0, 2], [-1e-9]),
    ("realtime_priority", [0, 99], [100, -1, 5.0, True]),
    ("max_obstacles", [1, 64], [0, 2.5]),
    ("mode", ["shadow"], ["Shadow", 1]),
    ("state_topic", ["a"], [""]),
    ("verify_step", [True], [1, "true"]),
    ("halfplanes", [[0, 1.0, 0, 2]], [[0, "a"], "a", [True]]),
    ("state_lower", [[None, 1]], [[0, "x"]]),
])
def test_check_accepts_and_refuses_by_the_entry(name, good, bad):
    for v in good:
        out = check(name, v)
        if SCHEMA[name].type is float:
            assert type(out) is float and out == v          # an integer is taken as the double
    for v in bad:
        with pytest.raises(ConfigError, match=rf"^{name}: "):
            check(name, v)


def test_range_message_names_the_bound():
    with pytest.raises(ConfigError, match=r"^alpha: must be > 0, got 0.0$"):
        check("alpha", 0.0)
    with pytest.raises(ConfigError, match=r"^realtime_priority: must be an integer in 0\.\.99, got 120$"):
        check("realtime_priority", 120)


def test_a_key_of_another_method_is_accepted_at_its_default_only():
    load_filter(CONFIG, overrides={"gatekeeper_candidates": 12, "backup_policy": "", "verify_step": False})
    with pytest.raises(ConfigError, match=r"^gatekeeper_candidates: does not apply to method 'pl_cbf'"):
        load_filter(CONFIG, overrides={"gatekeeper_candidates": 13})
    with pytest.raises(ConfigError, match=r"^verify_step: does not apply to method 'mps'"):
        load_filter(CONFIG, overrides={"method": "mps", "backup_policy": "stop", "verify_step": True})


def test_an_integer_in_a_file_is_the_double():
    a = load_filter(CONFIG, overrides={"alpha": 1, "barrier_margin": 1})
    b = load_filter(CONFIG, overrides={"alpha": 1.0, "barrier_margin": 1.0})
    assert float(a.params.barrier_margin) == float(b.params.barrier_margin) == 1.0
    assert a.params.alphas.tolist() == b.params.alphas.tolist()


def test_a_list_element_yaml_leaves_a_string_is_the_number():
    """PyYAML reads -1.0e9 (no exponent sign) as a string, ROS as the double (config/highway.yaml)."""
    assert check("state_lower", ["-1.0e9", -2, None]) == [-1.0e9, -2.0, None]
    with pytest.raises(ConfigError, match="^state_lower: must be a list of numbers"):
        check("state_lower", ["low"])
