"""The policy catalogue (plcbf_ros/policies/catalogue.py, docs/policies.md, plcbf-policies): the committed
file is the generated one, every parameter of every registered type is documented, and per model the
catalogue lists exactly the types a library of that model accepts (checked by building one-policy
libraries, not by the registry's own lookup), each with its parameters and defaults."""
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.core.registry import _VARIANTS, POLICY_TYPES
from plcbf_ros.models import MODELS, make_model
from plcbf_ros.policies import build_library
from plcbf_ros.policies.catalogue import catalogue

REPO = Path(__file__).resolve().parents[2]
DOCS = REPO / "docs" / "policies.md"


def _docs_sections() -> dict:
    """{model: {type: [(parameter, default cell)]}} read from docs/policies.md with regexes of their own."""
    out = {}
    for block in re.split(r"^## ", DOCS.read_text(), flags=re.M)[1:]:
        model = re.match(r"`([^`]+)`", block).group(1)
        out[model] = {}
        for tblock in re.split(r"^### ", block, flags=re.M)[1:]:
            ptype = re.match(r"`([^`]+)`", tblock).group(1)
            out[model][ptype] = re.findall(r"^\| `([^`]+)` \|[^|]*\|[^|]*\| ([^|]+) \|", tblock, re.M)
    return out


def _accepts(type_name, model) -> bool:
    """Whether build_library takes a one-policy library of this type for this model (required
    parameters as zeros of their shape)."""
    from plcbf_ros.core.registry import POLICY_TYPES as types

    shapes = {"scalar": (), "input": (model.m,), "position": (len(model.position_indices),), "state": (model.n,)}
    schema = types[type_name].schema
    for (t, m), pt in _VARIANTS.items():
        if t == type_name and m == model.name:
            schema = pt.schema
    params = {p: np.zeros(shapes[k]).tolist() for p, k in schema.items()}
    try:
        build_library([{"name": "p", "type": type_name, "params": params}], model)
        return True
    except ValueError as exc:
        assert ".type:" in str(exc), exc        # refused for its type, not for a parameter
        return False


def test_docs_policies_is_the_generated_catalogue():
    assert DOCS.read_text() == catalogue(), "docs/policies.md is out of date: run plcbf-policies --write-docs"


def test_every_parameter_of_every_type_has_units_and_a_meaning():
    for (type_name, model), ptype in _VARIANTS.items():
        assert set(ptype.doc) == set(ptype.schema), (type_name, model, set(ptype.doc) ^ set(ptype.schema))
        for name, (units, meaning) in ptype.doc.items():
            assert units.strip() and meaning.strip(), (type_name, model, name)


@pytest.mark.parametrize("model_name", list(MODELS))
def test_the_catalogue_lists_the_types_a_library_accepts_with_their_defaults(model_name):
    model = make_model(model_name)
    accepted = {t for t in POLICY_TYPES if _accepts(t, model)}
    listed = _docs_sections()[model_name]
    assert set(listed) == accepted, (sorted(set(listed) ^ accepted))
    for type_name, rows in listed.items():
        variant = _VARIANTS.get((type_name, model_name)) or _VARIANTS[(type_name, None)]
        assert [r[0] for r in rows] == list(variant.schema)
        for name, default in rows:
            if name in variant.defaults:
                assert float(default.strip("`")) == pytest.approx(float(variant.defaults[name]), rel=1e-9)
            else:
                assert default == "required"


def test_plcbf_policies_prints_one_model_and_refuses_an_unknown_one():
    run = [sys.executable, "-m", "plcbf_ros.policies.catalogue"]
    out = subprocess.run(run + ["vehicle"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout == catalogue("vehicle"), out.stderr
    assert out.stdout.startswith("## `vehicle`") and "### `lane_change`" in out.stdout and "## `quadrotor`" not in out.stdout
    bad = subprocess.run(run + ["boat"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr == "plcbf-policies: error: unknown model 'boat' (models: double_integrator, vehicle, quadrotor, " \
                         "unicycle)\n"


def test_plcbf_policies_is_a_console_script():
    assert '"plcbf-policies = plcbf_ros.policies.catalogue:main"' in (REPO / "setup.py").read_text()
