"""The layers of the code, declared once from the bottom, and kept: no module imports a
module of a higher layer (not even inside a function, where a lazy import would hide
the arrow up). The same list is drawn in ARCHITECTURE.md.

A package of a layer may import the layers below it and its own layer's packages;
``farm`` itself (its ``__init__``, holding ``__version__``) is part of the core.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Bottom first. Keep in step with ARCHITECTURE.md.
LAYERS: list[tuple[str, ...]] = [
    ("farm", "farm.contract", "farm.errors", "farm.settings", "farm.util"),
    ("farm.dataset",),
    ("farm.sample",),
    ("farm.scene", "farm.compositing", "farm.storage", "farm.broker"),
    ("farm.labels",),
    ("blender_jobs",),
    ("farm.scheduler",),
    ("farm.worker", "farm.local"),
    ("farm.export",),
    ("farm.evaluate",),
    ("farm.operator",),
    ("farm.dashboard",),
    ("farm.cli",),
]


def layer_of(module: str) -> int | None:
    """The layer of a module of ours (the longest declared prefix wins); None: not ours."""
    best: tuple[int, int] | None = None
    for level, packages in enumerate(LAYERS):
        for pkg in packages:
            ours = module == pkg or module.startswith(pkg + ".")
            if ours and (best is None or len(pkg) > best[0]):
                best = (len(pkg), level)
    return None if best is None else best[1]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, module: str) -> list[tuple[int, str]]:
    """``(line, module)`` for every import in the file, relative ones resolved."""
    is_package = path.name == "__init__.py"
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            # ``from farm import geometry`` imports the module farm.geometry.
            found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return found


def our_files() -> list[Path]:
    return sorted([*(ROOT / "farm").rglob("*.py"), *(ROOT / "blender_jobs").rglob("*.py")])


def upward_imports() -> list[str]:
    bad = []
    for path in our_files():
        module = module_name(path)
        own = layer_of(module)
        assert own is not None, f"{module} is in no layer: add its package to LAYERS"
        for line, name in imported_modules(path, module):
            target = layer_of(name)
            if target is not None and target > own and _is_module(name):
                bad.append(
                    f"{path.relative_to(ROOT)}:{line}: {module} (layer {own}) imports"
                    f" {name} (layer {target})"
                )
    return bad


def _is_module(name: str) -> bool:
    """Whether ``name`` is one of our modules or packages (not a name inside one)."""
    rel = Path(*name.split("."))
    return (ROOT / rel).with_suffix(".py").is_file() or (ROOT / rel / "__init__.py").is_file()


def test_every_package_of_ours_has_a_layer() -> None:
    packages = {module_name(p.parent) for p in our_files() if p.name == "__init__.py"}
    missing = sorted(p for p in packages if layer_of(p) is None)
    assert not missing, missing


def test_no_module_imports_a_higher_layer() -> None:
    bad = upward_imports()
    assert not bad, "imports up the layers:\n" + "\n".join(bad)


def test_the_check_sees_an_upward_import(tmp_path: Path) -> None:
    """The walk itself: a lazy import inside a function and a relative one are found."""
    pkg = tmp_path / "farm" / "dataset"
    pkg.mkdir(parents=True)
    src = pkg / "reader.py"
    src.write_text("def f():\n    from farm.scheduler import ledger\n    from ..cli import app\n")
    names = [name for _, name in imported_modules(src, "farm.dataset.reader")]
    assert "farm.scheduler.ledger" in names and "farm.cli.app" in names
    assert layer_of("farm.scheduler.ledger") > layer_of("farm.dataset.reader")  # type: ignore[operator]


@pytest.mark.parametrize("doc", ["ARCHITECTURE.md"])
def test_the_architecture_document_lists_the_same_layers(doc: str) -> None:
    text = (ROOT / doc).read_text()
    for packages in LAYERS:
        for pkg in packages:
            if pkg != "farm":
                assert f"`{pkg}`" in text, f"{doc} does not name {pkg}"


# -- import cycles -------------------------------------------------------------------


def _modules_under(root: Path) -> dict[str, Path]:
    """Our modules under ``root`` (farm/ and blender_jobs/): dotted name -> file."""
    files = [*(root / "farm").rglob("*.py"), *(root / "blender_jobs").rglob("*.py")]
    out = {}
    for path in sorted(files):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The module a ``from X import ...`` names, a relative ``X`` resolved."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


class ImportGraph:
    """Which of our modules imports which: every ``import`` in a file counts, at the top,
    inside a function (a lazy import) or under ``if TYPE_CHECKING:``.

    ``import a.b`` and ``from a import b`` (``b`` a module) are edges to ``a.b``; a
    package's own ``__init__`` is the node of its dotted name. ``from pkg import name``
    (``name`` not a module) is an edge to ``pkg``'s ``__init__``, except where that
    ``__init__`` only re-exports ``name`` from one of its submodules and the importer
    lies outside ``pkg``: then the edge goes to the module that defines ``name``. An
    ``__init__`` that gathers a package's names would otherwise join every importer of
    one of them to every module of the package. Inside ``pkg`` the edge stays on the
    ``__init__`` (a submodule that imports its package's ``__init__`` runs while that
    ``__init__`` is half done). The parent packages an import runs first are no edges:
    every submodule would otherwise be in a cycle with an ``__init__`` that imports it.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self.files = _modules_under(root)
        self.trees = {m: ast.parse(p.read_text(), str(p)) for m, p in self.files.items()}
        self._reexports = {m: self._reexports_of(m) for m in self.files if self._is_package(m)}
        self.edges: dict[str, dict[str, int]] = {m: self._edges_of(m) for m in self.files}

    def _is_package(self, module: str) -> bool:
        return self.files[module].name == "__init__.py"

    def _reexports_of(self, package: str) -> dict[str, str]:
        """``name -> module`` for each ``from <submodule> import name`` in the package's
        ``__init__`` (at any depth: a ``TYPE_CHECKING`` block's re-exports count)."""
        out: dict[str, str] = {}
        for node in ast.walk(self.trees[package]):
            if isinstance(node, ast.ImportFrom):
                source = _absolute(node, package, True)
                if source.startswith(package + ".") and source in self.files:
                    for alias in node.names:
                        out[alias.asname or alias.name] = source
        return out

    def _defining_module(self, package: str, name: str, importer: str) -> str:
        """Where ``from package import name`` leads (see the class's docstring)."""
        seen = set()
        while (
            package in self._reexports
            and name in self._reexports[package]
            and not importer.startswith(package + ".")
            and package not in seen
        ):
            seen.add(package)
            package = self._reexports[package][name]
        return package

    def _edges_of(self, module: str) -> dict[str, int]:
        """``target -> first line`` of each of our modules ``module`` imports."""
        found: dict[str, int] = {}

        def add(target: str, line: int) -> None:
            if target in self.files and target != module:
                found.setdefault(target, line)

        for node in ast.walk(self.trees[module]):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    add(alias.name, node.lineno)
            elif isinstance(node, ast.ImportFrom):
                source = _absolute(node, module, self._is_package(module))
                for alias in node.names:
                    sub = f"{source}.{alias.name}"
                    if sub in self.files:
                        add(sub, node.lineno)
                    else:
                        add(self._defining_module(source, alias.name, module), node.lineno)
        return found

    def cycles(self) -> list[list[str]]:
        """Each strongly connected group of two or more modules (Tarjan), sorted."""
        index: dict[str, int] = {}
        low: dict[str, int] = {}
        stack: list[str] = []
        on_stack: set[str] = set()
        groups: list[list[str]] = []

        def visit(v: str) -> None:
            index[v] = low[v] = len(index)
            stack.append(v)
            on_stack.add(v)
            for w in self.edges[v]:
                if w not in index:
                    visit(w)
                    low[v] = min(low[v], low[w])
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
            if low[v] == index[v]:
                group = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    group.append(w)
                    if w == v:
                        break
                if len(group) > 1:
                    groups.append(sorted(group))

        for v in sorted(self.edges):
            if v not in index:
                visit(v)
        return sorted(groups)

    def describe(self, group: list[str]) -> str:
        """A cycle's modules with the lines that import each other within it."""
        members = set(group)
        lines = [
            f"  {self.files[m].relative_to(self.root)}:{line}: {m} -> {target}"
            for m in group
            for target, line in sorted(self.edges[m].items())
            if target in members
        ]
        return " <-> ".join(group) + "\n" + "\n".join(lines)


#: Cycles known and still to be taken apart (none): a cycle within one of these sets is
#: let through, and an entry must go once its cycle is gone.
PENDING_CYCLES: tuple[frozenset[str], ...] = ()


def test_no_import_cycles() -> None:
    """No two of our modules import each other, directly or round a loop, not even
    through a lazy import inside a function or one under ``if TYPE_CHECKING:``: shared
    things move down to a module both can import."""
    graph = ImportGraph(ROOT)
    found = graph.cycles()
    bad = [g for g in found if not any(set(g) <= pending for pending in PENDING_CYCLES)]
    assert not bad, "import cycles:\n" + "\n".join(graph.describe(g) for g in bad)
    gone = [p for p in PENDING_CYCLES if not any(set(g) <= p for g in found)]
    assert not gone, f"no longer a cycle, remove it from PENDING_CYCLES: {gone}"


def _plant(root: Path, files: dict[str, str]) -> None:
    for rel, text in {"farm/__init__.py": "", "blender_jobs/__init__.py": "", **files}.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


@pytest.mark.parametrize(
    "b_imports_a",
    [
        "def f():\n    from farm.pkg.a import A\n",  # lazy, inside a function
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from farm.pkg.a import A\n",
        "from . import a\n",  # relative, of a module
        "import farm.pkg.a\n",
    ],
    ids=["lazy", "type-checking", "relative", "plain"],
)
def test_the_cycle_check_sees_a_planted_cycle(tmp_path: Path, b_imports_a: str) -> None:
    _plant(
        tmp_path,
        {
            "farm/pkg/__init__.py": "",
            "farm/pkg/a.py": "from farm.pkg.b import B\nA = 1\n",
            "farm/pkg/b.py": b_imports_a + "B = 2\n",
            "blender_jobs/x.py": "from farm.pkg import a\n",  # not in the loop
        },
    )
    assert ImportGraph(tmp_path).cycles() == [["farm.pkg.a", "farm.pkg.b"]]


def test_the_cycle_check_sees_a_cycle_through_a_package_init(tmp_path: Path) -> None:
    """A submodule that takes a name from its own package's ``__init__``, which imports
    that submodule: the ``__init__`` runs half done."""
    _plant(
        tmp_path,
        {
            "farm/pkg/__init__.py": "from farm.pkg.a import A\nfrom farm.pkg.b import B\n",
            "farm/pkg/a.py": "A = 1\n",
            "farm/pkg/b.py": "def f():\n    from farm.pkg import A\nB = 2\n",
        },
    )
    assert ImportGraph(tmp_path).cycles() == [["farm.pkg", "farm.pkg.b"]]


def test_a_reexporting_package_init_makes_no_false_cycle(tmp_path: Path) -> None:
    """``from farm.core import A`` outside ``farm.core`` depends on where ``A`` is
    defined, not on every module the ``__init__`` gathers (one of which imports the
    importer, lazily)."""
    _plant(
        tmp_path,
        {
            "farm/core/__init__.py": "from farm.core.a import A\nfrom farm.core.b import B\n",
            "farm/core/a.py": "A = 1\n",
            "farm/core/b.py": "def f():\n    from farm.user import U\nB = 2\n",
            "farm/user.py": "from farm.core import A\nU = A\n",
        },
    )
    graph = ImportGraph(tmp_path)
    assert graph.edges["farm.user"] == {"farm.core.a": 1}
    assert graph.cycles() == []
