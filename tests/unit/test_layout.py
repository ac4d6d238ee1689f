"""The package's imports form layers: every import points down :data:`LAYERS` (between packages as
between modules), no module imports one that imports it back, the data and model layers never import
a command, and no module imports another's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import oia_lightning

PACKAGE = Path(oia_lightning.__file__).parent
# Modules that are commands (they parse arguments, start runs): nothing below them imports one.
COMMANDS = {"cli", "cli.data", "cli.detector", "experiments.cache", "experiments.ablations", "experiments.report"}
COMMANDS |= {"experiments.demo", "experiments.pipeline", "experiments.export"}
#: The package's layers, lowest first: a module imports only from its own layer or one below it.
#: The top-level modules are the task's definitions (labels, metrics, errors); each other layer is a
#: subpackage.
LAYERS = (
    "labels",
    "errors",
    "metrics",
    "runtime",
    "data",
    "models",
    "detector",
    "outputs",
    "evaluation",
    "cli",
    "experiments",
)
#: The most modules the package keeps at its top level (the rest live in their layer's subpackage).
MAX_TOP_LEVEL = 8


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
    assert {"experiments.cache", "data.features", "runtime.runs", "experiments.report"} <= set(graph)  # it sees all
    assert _cycles(graph) == []


def test_data_and_models_never_import_a_command():
    graph = _imports()
    below = [m for m in graph if m.startswith(("data.", "models.")) and m not in COMMANDS]
    assert {m: sorted(graph[m] & COMMANDS) for m in below if graph[m] & COMMANDS} == {}


def _upward(graph: dict[str, set[str]]) -> list[str]:
    """Every import that points up :data:`LAYERS` (``"module -> imported"``)."""
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    return sorted(
        f"{m} -> {n}"
        for m, names in graph.items()
        for n in names
        if rank[n.split(".")[0]] > rank.get(m.split(".")[0], len(LAYERS))
    )


def test_every_import_points_down_the_layers():
    graph = _imports()
    assert {m.split(".")[0] for m in graph} - {"__init__"} == set(LAYERS)  # each module in a layer, each layer used
    assert _upward(graph) == []


def test_the_layer_check_finds_an_import_that_points_up():
    assert _upward({"data.features": {"models.weights", "runtime.files"}, "models.weights": set()}) == [
        "data.features -> models.weights"
    ]


def test_at_most_eight_modules_sit_at_the_top_level():
    top = sorted(f.stem for f in PACKAGE.glob("*.py") if f.stem != "__init__")
    assert "labels" in top and len(top) + 1 <= MAX_TOP_LEVEL, top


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
MAX_LINES = 500
#: The LightningModule composes the components and their loss; the rest lives beside it.
MAX_MODULE_LINES = 450


def test_no_module_is_longer_than_a_reader_can_hold():
    lengths = {str(f.relative_to(PACKAGE)): len(f.read_text().splitlines()) for f in PACKAGE.rglob("*.py")}
    assert max(lengths.values()) > 300  # the scan sees the package
    assert {f: n for f, n in lengths.items() if n > MAX_LINES} == {}


def test_the_lightning_module_stays_slim():
    lines = len((PACKAGE / "models" / "oia_module.py").read_text().splitlines())
    assert 300 < lines <= MAX_MODULE_LINES, lines
