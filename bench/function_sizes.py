"""File size, class sizes and the longest functions of Python files (lines, by ``ast``).

.venv/bin/python bench/function_sizes.py avo_ros/planner_node.py [--top 5]
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path


def sizes(path: Path, top: int) -> list[str]:
    text = path.read_text(encoding="utf-8")
    tree = ast.parse(text)
    out = [f"{path}: {len(text.splitlines())} lines"]
    funcs: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            out.append(f"  class {node.name}: {node.end_lineno - node.lineno + 1} lines")  # type: ignore[operator]
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            funcs.append((node.end_lineno - node.lineno + 1, node.name))  # type: ignore[operator]
    for n, name in sorted(funcs, reverse=True)[:top]:
        out.append(f"  {name}: {n} lines")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path)
    parser.add_argument("--top", type=int, default=5, help="longest functions to list (default 5)")
    args = parser.parse_args()
    for f in args.files:
        print("\n".join(sizes(f, args.top)))


if __name__ == "__main__":
    main()
