"""The package's layering: no import cycle, no import from a lower layer into a higher one, and every
module importable as a program's first import.

The imports are read from the source with ``ast`` (function-level imports included: a lazy import is
still a dependency), relative imports resolved, ``from pkg import sub`` counted as an import of the
submodule. LAYERS lists the layers bottom to top; a module may import its own layer and the layers below.
"""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "plcbf_ros"

# Bottom to top. A layer is a module or a package prefix; plcbf_ros itself (__init__) is the bottom.
LAYERS = (
    ("plcbf_ros", "plcbf_ros.precision"),
    ("plcbf_ros.models",),
    ("plcbf_ros.core",),
    ("plcbf_ros.policies",),
    ("plcbf_ros.methods",),
    ("plcbf_ros.scenarios",),
    ("plcbf_ros.parameters", "plcbf_ros.config"),     # the parameter table, the composition root
    ("plcbf_ros.runtime",),
    ("plcbf_ros.ros",),
    ("plcbf_ros.nodes",),
    ("plcbf_ros.launch",),
    ("plcbf_ros.replay",),
    ("plcbf_ros.experiments",),
    ("plcbf_ros.testing",),
)


def module_name(path: Path, root: Path = PACKAGE) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(root: Path = PACKAGE) -> dict:
    """{module name: source path} of every module of the package (``__main__`` files excluded)."""
    return {module_name(p, root): p for p in sorted(root.rglob("*.py")) if p.name != "__main__.py"}


def imports_of(name: str, path: Path, known: set) -> set:
    """The package modules ``name`` (at ``path``) imports, anywhere in its source."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:          # `import plcbf_ros.core.rollout as r` -> the module itself
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def import_graph(root: Path = PACKAGE) -> dict:
    mods = modules(root)
    known = set(mods)
    return {m: imports_of(m, p, known) for m, p in mods.items()}


def cycles(graph: dict) -> list:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(max(1000, 10 * len(graph)))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def layer_of(name: str, layers=LAYERS) -> int:
    """Index of the most specific layer entry that ``name`` is or lies under."""
    best, best_len = None, -1
    for i, entries in enumerate(layers):
        for e in entries:
            if (name == e or name.startswith(e + ".")) and len(e) > best_len:
                best, best_len = i, len(e)
    if best is None:
        raise KeyError(f"{name}: in no layer of test_layout.LAYERS (add it)")
    return best


def upward_imports(graph: dict, layers=LAYERS) -> list:
    return sorted((a, b) for a, deps in graph.items() for b in deps if layer_of(b, layers) > layer_of(a, layers))


def test_no_import_cycles():
    found = cycles(import_graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_no_upward_imports():
    bad = upward_imports(import_graph())
    assert not bad, "imports from a lower layer into a higher one: " + "; ".join(f"{a} -> {b}" for a, b in bad)


def test_every_module_is_in_a_layer():
    for m in modules():
        layer_of(m)


def test_the_checks_find_a_cycle_and_an_upward_import(tmp_path):
    """The detectors on a package written here: a cycle a -> b -> a through a lazy import, and core -> methods."""
    pkg = tmp_path / "plcbf_ros"
    (pkg / "core").mkdir(parents=True)
    (pkg / "methods").mkdir()
    for f in ("__init__.py", "core/__init__.py", "methods/__init__.py"):
        (pkg / f).write_text("")
    (pkg / "core" / "a.py").write_text("from . import b\n")
    (pkg / "core" / "b.py").write_text("def f():\n    from .a import g\n")
    (pkg / "core" / "c.py").write_text("from ..methods.m import step\n")
    (pkg / "methods" / "m.py").write_text("from ..core import c\n")
    graph = import_graph(pkg)
    assert graph["plcbf_ros.core.a"] == {"plcbf_ros.core.b"}
    assert cycles(graph) == [["plcbf_ros.core.a", "plcbf_ros.core.b"], ["plcbf_ros.core.c", "plcbf_ros.methods.m"]]
    assert upward_imports(graph) == [("plcbf_ros.core.c", "plcbf_ros.methods.m")]


IMPORT_ALONE = r"""
import importlib, sys, traceback
failed = []
for name in sys.argv[1:]:
    for m in [m for m in sys.modules if m == "plcbf_ros" or m.startswith("plcbf_ros.")]:
        del sys.modules[m]
    try:
        importlib.import_module(name)
    except Exception as exc:
        failed.append(f"{name}: {type(exc).__name__}: {exc}")
print("\n".join(failed))
sys.exit(1 if failed else 0)
"""


def test_every_module_imports_as_a_programs_first_import():
    """Each module imported first, with no other plcbf_ros module loaded (third-party modules stay cached:
    what breaks a first import inside the package is an import cycle or a missing registration)."""
    names = sorted(modules())
    proc = subprocess.run([sys.executable, "-c", IMPORT_ALONE, *names], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]


@pytest.mark.parametrize("statement", ["from plcbf_ros.methods.pl_cbf import SafetyFilter",
                                       "from plcbf_ros.methods import mps"])
def test_first_imports_in_a_fresh_interpreter(statement):
    proc = subprocess.run([sys.executable, "-c", statement], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
