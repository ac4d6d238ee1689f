"""The package's imports form layers: no module imports one that (directly or not) imports it back,
the data and model layers never import a command, and no module imports another's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import oia_lightning

PACKAGE = Path(oia_lightning.__file__).parent
# Modules that are commands (they parse arguments, start runs): nothing below them imports one.
COMMANDS = {"cli", "cache", "ablations", "report", "demo", "data.commands", "detector.cli"}


def _imports() -> dict[str, set[str]]:
    """{module: package modules it imports anywhere in it (also inside functions)}."""
    files = {
        ".".join(f.relative_to(PACKAGE).with_suffix("").parts).removesuffix(".__init__"): f
        for f in PACKAGE.rglob("*.py")
    }
    graph: dict[str, set[str]] = {m: set() for m in files}
    for module, file in files.items():
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("oia_lightning"):
                base = node.module.removeprefix("oia_lightning").lstrip(".")
                names = [base] + [f"{base}.{a.name}".lstrip(".") for a in node.names]
            elif isinstance(node, ast.Import):
                names = [
                    a.name.removeprefix("oia_lightning").lstrip(".")
                    for a in node.names
                    if a.name.startswith("oia_lightning")
                ]
            else:
                continue
            graph[module] |= {n for n in names if n in files and n not in (module, "__init__", "")}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    state: dict[str, str] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(u: str) -> None:
        state[u] = "open"
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == "open":
                found.append(stack[stack.index(v) :] + [v])
            elif v not in state:
                visit(v)
        stack.pop()
        state[u] = "done"

    for u in sorted(graph):
        if u not in state:
            visit(u)
    return found


def _private_imports(source: str) -> list[str]:
    """``from oia_lightning.X import _name`` (or a relative ``from .X import _name``) anywhere in
    ``source``, also inside functions: ``"line: module._name"`` each. Dunder names are public."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.ImportFrom):
            continue
        module = node.module or ""
        if not (node.level or module == "oia_lightning" or module.startswith("oia_lightning.")):
            continue
        for alias in node.names:
            if alias.name.startswith("_") and not (alias.name.startswith("__") and alias.name.endswith("__")):
                found.append(f"{node.lineno}: {'.' * node.level}{module}.{alias.name}")
    return found


def test_no_import_circles():
    graph = _imports()
    assert {"cache", "data.features", "runs", "report", "ablations"} <= set(graph)  # the scan sees the package
    assert _cycles(graph) == []


def test_data_and_models_never_import_a_command():
    graph = _imports()
    below = [m for m in graph if m.startswith(("data.", "models.")) and m not in COMMANDS]
    assert {m: sorted(graph[m] & COMMANDS) for m in below if graph[m] & COMMANDS} == {}


def test_the_finders_cycle_check_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c", "a"]]


def test_no_module_imports_another_modules_private_name():
    """A name with a leading underscore is its module's own: what another module needs is public
    (and named so), wherever it lives."""
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 40  # the scan sees the package
    found = {str(f.relative_to(PACKAGE)): hits for f in files if (hits := _private_imports(f.read_text()))}
    assert found == {}


def test_the_private_import_check_finds_one_inside_a_function():
    source = "from oia_lightning.cli import main\n\ndef f():\n    from oia_lightning.models import backbones, _x as y\n"
    assert _private_imports(source) == ["4: oia_lightning.models._x"]
    assert _private_imports(
        "from .weights import _is_path\nfrom torch import _C\nfrom oia_lightning import __version__\n"
    ) == ["1: .weights._is_path"]


#: The longest a module may grow before it is split by concern (a reader should see one at a time).
MAX_LINES = 650


def test_no_module_is_longer_than_a_reader_can_hold():
    lengths = {str(f.relative_to(PACKAGE)): len(f.read_text().splitlines()) for f in PACKAGE.rglob("*.py")}
    assert max(lengths.values()) > 300  # the scan sees the package
    assert {f: n for f, n in lengths.items() if n > MAX_LINES} == {}
