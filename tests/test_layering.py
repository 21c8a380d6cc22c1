"""Import structure: the core knows no task or dataset, and task plugins do not depend on the command line."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path, lazy: bool = True) -> set[str]:
    """Every module ``path`` imports, at the top or inside functions (``lazy``: ast.walk sees both)."""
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


#: the layers of the core, bottom up: a layer imports nothing from a layer above it
LAYERS = {
    "gf/sampling": ("gf.module", "gf.diffusion", "gf.evaluation", "gf.cli", "gf.tasks", "gf.training"),
    "gf/guidance": ("gf.module", "gf.diffusion", "gf.evaluation", "gf.cli", "gf.sampling"),
    "gf/training": ("gf.module", "gf.diffusion", "gf.evaluation", "gf.cli", "gf.sampling"),
    "gf/module.py": ("gf.evaluation", "gf.cli", "gf.tasks"),
    "gf/diffusion.py": ("gf.evaluation", "gf.cli", "gf.tasks"),
    "gf/evaluation": ("gf.cli",),
}


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_core_layers_import_nothing_from_above(layer):
    forbidden = LAYERS[layer]
    target = ROOT / layer
    files = [target] if target.suffix == ".py" else sorted(target.rglob("*.py"))
    assert files, layer
    bad = {str(p.relative_to(ROOT)): sorted(m for m in imported_modules(p, lazy=True)
                                            if any(m == f or m.startswith(f + ".") for f in forbidden))
           for p in files}
    assert not {k: v for k, v in bad.items() if v}, f"{layer} must not import {forbidden}"


@pytest.mark.parametrize("module", ["gf.module", "gf.diffusion", "gf.sampling"])
def test_importing_the_model_loads_no_evaluation_module(module):
    """Importing the model (or the samplers) loads no evaluation, task or command-line module, in a fresh process."""
    import subprocess
    import sys

    code = (f"import sys, {module}; "
            "print(sorted(m for m in sys.modules if m.split('.')[:2] in (['gf', 'evaluation'], ['gf', 'cli']) "
            "or m.split('.')[0] == 'tasks'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout
