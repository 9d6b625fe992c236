"""The policy catalogue: per model, every policy type a library entry may name (``type:``), its parameters
with shape, units, default and meaning, and what it does, generated from the policy registry
(core/registry.py: each registration's schema, defaults and ``doc``, and the function's docstring).

``plcbf-policies [MODEL]`` prints it (``python -m plcbf_ros.policies.catalogue``); ``--write-docs``
writes docs/policies.md, which a test keeps equal to the generated text.
"""
from __future__ import annotations

import argparse
import inspect
import sys
from pathlib import Path

from ..core.registry import _VARIANTS, POLICY_TYPES, PolicyType, resolve_policy_type
from ..models import MODELS, make_model

DOCS = Path(__file__).resolve().parents[2] / "docs" / "policies.md"
PROG = "plcbf-policies"
HEADER = """# Policy catalogue

Generated from the policy registry by `plcbf-policies --write-docs` (`plcbf_ros/policies/catalogue.py`);
`plcbf-policies MODEL` prints one model's part. A library entry (`library_file` or inline `library`,
[node.md](node.md#parameters)) is `{name, type, params, alpha, count}`: `type` is one of the types below
for the filter's `model`, `params` sets any of the type's parameters (the others take the default; a
parameter without one must be given), `alpha` its class-K gain (default: the filter's `alpha`), and
`count: P`, for the types that say so, stands for P policies named `<name>_<i>`. Shapes: `scalar`, or
one value per input or position coordinate of the model, in the order given.
"""


def types_for(model_name: str) -> list:
    """The policy type names a library of ``model_name`` may use, generic ones ('any model') last."""
    names = [t for t in POLICY_TYPES if resolve_policy_type(t, model_name) is not None]
    own = sorted(t for t in names if (t, model_name) in _VARIANTS)
    return own + sorted(t for t in names if t not in own)


def _one_line(text: str) -> str:
    return " ".join((text or "").split()).replace("|", "\\|")


def _shape(kind: str, model) -> str:
    if kind == "scalar":
        return "scalar"
    names = {"input": model.input_names, "position": [model.state_names[i] for i in model.position_indices],
             "state": model.state_names}[kind]
    return f"{kind} [{', '.join(names)}]"


def _default(ptype: PolicyType, name: str) -> str:
    if name not in ptype.defaults:
        return "required"
    v = ptype.defaults[name]
    return f"`{v:.10g}`" if isinstance(v, (int, float)) else f"`{v}`"


def type_section(type_name: str, model) -> str:
    """One type's entry: what it does, then its parameter table."""
    ptype = resolve_policy_type(type_name, model.name)
    scope = "any model" if ptype.models is None else f"model `{model.name}`"
    lines = [f"### `{type_name}`", "", f"({scope}{', stateful: carries a memory along the rollout' if ptype.stateful else ''}) "
             + _one_line(inspect.getdoc(ptype.fn))]
    if ptype.expand is not None:
        lines += ["", "`count: P` expands it: " + _one_line(inspect.getdoc(ptype.expand))]
    lines.append("")
    if not ptype.schema:
        lines += ["No parameters.", ""]
        return "\n".join(lines)
    lines += ["| parameter | shape | units | default | meaning |", "|---|---|---|---|---|"]
    for name, kind in ptype.schema.items():
        units, meaning = ptype.doc.get(name, ("?", "undocumented"))
        lines.append(f"| `{name}` | {_shape(kind, model)} | {units} | {_default(ptype, name)} | {_one_line(meaning)} |")
    lines.append("")
    return "\n".join(lines)


def model_section(model_name: str) -> str:
    """A model's catalogue: its state and inputs, then every type it may use."""
    model = make_model(model_name)
    box = ", ".join(f"{n} in [{lo:g}, {hi:g}]" for n, lo, hi in zip(model.input_names, model.u_min, model.u_max))
    parts = [f"## `{model_name}`", "", f"States `{' '.join(model.state_names)}`; inputs {box}.", ""]
    parts += [type_section(t, model) for t in types_for(model_name)]
    return "\n".join(parts) + "\n"


def catalogue(model_name: str | None = None) -> str:
    """The catalogue as markdown: one model's part, or (None) the whole of docs/policies.md."""
    if model_name is not None:
        return model_section(model_name)
    return HEADER + "\n" + "\n".join(model_section(m).rstrip("\n") + "\n" for m in MODELS)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description="The policy types of each model: parameters with units "
                                                        "and defaults, and what each policy does.")
    ap.add_argument("model", nargs="?", help=f"one model ({', '.join(MODELS)}); default: all")
    ap.add_argument("--write-docs", action="store_true", help=f"write the whole catalogue into {DOCS}")
    args = ap.parse_args(argv)
    if args.model is not None and args.model not in MODELS:
        print(f"{PROG}: error: unknown model '{args.model}' (models: {', '.join(MODELS)})", file=sys.stderr)
        return 2
    if args.write_docs:
        DOCS.write_text(catalogue())
        print(f"wrote {DOCS}")
        return 0
    sys.stdout.write(catalogue(args.model))
    return 0


if __name__ == "__main__":
    sys.exit(main())
