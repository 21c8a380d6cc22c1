"""Import structure: the core knows no task or dataset, and task plugins do not depend on the command line."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("package,forbidden", [("gf", ("tasks", "datamodules")), ("tasks", ("gf.cli",)),
                                               ("datamodules", ("gf.cli", "tasks"))])
def test_layering(package, forbidden):
    bad = {
        str(p.relative_to(ROOT)): sorted(m for m in imported_modules(p) if any(m == f or m.startswith(f + ".") for f in forbidden))
        for p in (ROOT / package).rglob("*.py")
    }
    assert not {k: v for k, v in bad.items() if v}, f"{package}/ must not import {forbidden}"
