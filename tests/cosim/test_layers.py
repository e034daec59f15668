"""The folders of cosim/ are its layers, and imports point one way between them."""

import ast

from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "cosim"

# What each layer may import of cosim (itself included); cocmt may be imported anywhere.
ALLOWED = {
    "core": {"core"},
    "scene": {"core", "scene"},
    "wire": {"core", "wire"},
    "link": {"core", "link"},
    "learn": {"core", "scene", "learn"},
    "sim": {"core", "scene", "wire", "link", "sim"},
    "cli": {"core", "scene", "wire", "link", "learn", "sim"},
}


def _imports(path: Path) -> set[str]:
    """The cosim layers a module imports, top level or inside functions."""
    layers = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "cosim" and len(parts) > 1 and parts[1] in ALLOWED:
                layers.add(parts[1])
    return layers


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        layer = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        if layer != "__init__":
            yield layer, path


@pytest.mark.parametrize("layer, path", list(_modules()), ids=lambda v: str(v))
def test_imports_point_one_way(layer, path):
    assert layer in ALLOWED, f"{path} lies outside the layers {sorted(ALLOWED)}"
    assert _imports(path) <= ALLOWED[layer], f"{path} imports {_imports(path) - ALLOWED[layer]}"


def test_cocmt_imports_nothing_of_cosim():
    for path in (PACKAGE.parent / "cocmt").rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                assert not (node.module or "").startswith("cosim"), path
            elif isinstance(node, ast.Import):
                assert not any(a.name.startswith("cosim") for a in node.names), path


def test_the_top_level_is_the_cli_alone():
    assert sorted(p.name for p in PACKAGE.glob("*.py")) == ["__init__.py", "cli.py"]


def test_a_run_does_not_import_the_training_losses():
    """A sweep point is a fresh interpreter: the losses (and SciPy's assignment solver)
    are training's, and matplotlib only draws figures, so importing the run's modules
    leaves them out."""
    import subprocess
    import sys

    probe = ("import sys, cosim.cli, cosim.sim.runner, cosim.sim.sweep; "
             "print(sorted(m for m in ('cocmt.losses', 'cocmt.matcher', 'scipy.optimize') "
             "if m in sys.modules), 'matplotlib.pyplot' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[] False"
    import cocmt

    assert cocmt.SetLoss.__module__ == "cocmt.losses"    # still there on first use
