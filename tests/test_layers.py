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
    ("farm.render", "farm.storage", "farm.broker"),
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
