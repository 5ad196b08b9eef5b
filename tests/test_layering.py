"""The package layering goes one way: heracles_jax -> envs -> train -> eval. Checked on the source (every
import statement, lazy ones inside functions included), so a violation fails before it can form a cycle."""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
ORDER = ("heracles_jax", "envs", "train", "eval")


def imported_packages(path: pathlib.Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out & set(ORDER)


@pytest.mark.parametrize("package", ORDER)
def test_no_package_imports_a_layer_above_it(package):
    above = set(ORDER[ORDER.index(package) + 1:])
    bad = {str(f.relative_to(ROOT)): sorted(imported_packages(f) & above)
           for f in sorted((ROOT / package).rglob("*.py")) if imported_packages(f) & above}
    assert not bad, f"{package} must not import {sorted(above)}: {bad}"


def test_the_check_sees_lazy_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from train import ppo\n    import eval.sim2sim\n")
    assert imported_packages(f) == {"train", "eval"}
