"""Every ``from <project module> import name`` in the project resolves, the lazy ones inside
functions included: a name that moved (a refactor) fails here instead of mid-run in a bench or a
rarely taken branch (bench/pipeline.py imported tilt_from_vertical from its old module and died
after launching its first graph)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("avo_core", "avo_rclpy", "avo_ros", "sim_bridge", "hardware_bridge")
SOURCES = [*PACKAGES, "bench"]


def _project_imports(paths: list[Path]) -> dict[tuple[str, str], list[str]]:
    """(module, name) -> where it is imported ('path:line')."""
    found: dict[tuple[str, str], list[str]] = {}
    for path in paths:
        shown = path.relative_to(ROOT) if ROOT in path.parents else path.name
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if not isinstance(node, ast.ImportFrom) or node.level or node.module is None:
                continue
            if node.module.split(".")[0] in PACKAGES:
                for alias in node.names:
                    found.setdefault((node.module, alias.name), []).append(f"{shown}:{node.lineno}")
    return found


def _missing(imports: dict[tuple[str, str], list[str]]) -> list[str]:
    missing = []
    for (module, name), where in sorted(imports.items()):
        mod = importlib.import_module(module)
        if name == "*" or hasattr(mod, name):
            continue
        try:  # a submodule: `from pkg import sub`
            importlib.import_module(f"{module}.{name}")
        except ModuleNotFoundError:
            missing.append(f"{', '.join(where)}: from {module} import {name}")
    return missing


def test_every_project_import_names_something_that_exists() -> None:
    imports = _project_imports([p for top in SOURCES for p in sorted((ROOT / top).rglob("*.py"))])
    assert len(imports) > 100  # the walk saw the project
    missing = _missing(imports)
    assert not missing, "imports of names that do not exist:\n" + "\n".join(missing)


def test_a_moved_name_is_caught(tmp_path: Path) -> None:
    # the import bench/pipeline.py had, inside a function, after the name moved
    script = tmp_path / "script.py"
    script.write_text(
        "def f():\n    from avo_core.estimation import tilt_from_vertical\n"
        "    from avo_core.objects.rotations_np import tilt_from_vertical as ok\n"
    )
    assert _missing(_project_imports([script])) == [
        "script.py:2: from avo_core.estimation import tilt_from_vertical"
    ]
