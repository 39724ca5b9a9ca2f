"""The design pages the code cites live in docs/, with the sections the citations name; the
tuning index in results/tuning/ covers every run folder and every anchor the config points at."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from avo_core.config import load_config

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
TUNING = ROOT / "results" / "tuning"
# Where citations live: the packages, the interfaces, the bench scripts, the tests, the top files.
SOURCES = (
    "avo_core",
    "avo_rclpy",
    "avo_ros",
    "sim_bridge",
    "hardware_bridge",
    "msgs_schemas",
    "bench",
    "tests",
)
TOP_FILES = ("README.md", "Makefile", "pyproject.toml")
SUFFIXES = {".py", ".yaml", ".md", ".msg", ".srv", ".toml", ".txt"}
PAGES = "FORMULATION|ARCHITECTURE|HARDWARE|SIMULATION|STYLE"
# "docs/FORMULATION.md section 6", "FORMULATION.md sections 1-4", "docs/SIMULATION.md section 2, trap 6"
CITATION = re.compile(
    rf"(?:docs/)?(?P<page>{PAGES})(?:\.md)?(?:'s)?"
    r"(?: sections? (?P<first>\d+)(?:-(?P<last>\d+))?(?:, trap (?P<trap>\d+))?)?"
)
TUNING_ANCHOR = re.compile(r"results/tuning/README\.md#(?P<anchor>[a-z0-9-]+)")


def _source_files() -> list[Path]:
    files = [ROOT / name for name in TOP_FILES if (ROOT / name).is_file()]
    for top in SOURCES:
        for path in sorted((ROOT / top).rglob("*")):
            parts = path.relative_to(ROOT).parts
            skipped = any(part in ("build", "_build") or part.startswith(".") for part in parts)
            if path.suffix in SUFFIXES and path.is_file() and not skipped:
                files.append(path)
    return [f for f in files if f.resolve() != Path(__file__).resolve()]


def _sections(page: Path) -> dict[int, str]:
    """Numbered sections ('## N. Title') of a docs page -> their text."""
    text = page.read_text(encoding="utf-8")
    parts = re.split(r"^## (\d+)\. .*$", text, flags=re.MULTILINE)
    return {int(parts[i]): parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    return re.sub(r"[^a-z0-9 -]", "", heading.strip().lower()).replace(" ", "-")


def _citations() -> list[tuple[str, re.Match[str]]]:
    found = []
    for path in _source_files():
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for m in CITATION.finditer(line):
                found.append((f"{path.relative_to(ROOT)}:{lineno}", m))
    return found


def test_every_cited_design_page_and_section_is_in_docs() -> None:
    citations = _citations()
    assert len(citations) > 30  # the scan sees the code's citations
    problems = []
    for where, m in citations:
        page = DOCS / f"{m['page']}.md"
        if not page.is_file():
            problems.append(f"{where}: cites {m[0]!r}, but docs/{page.name} does not exist")
            continue
        if m["first"] is None:
            continue
        sections = _sections(page)
        last = int(m["last"] or m["first"])
        for n in range(int(m["first"]), last + 1):
            if n not in sections:
                problems.append(f"{where}: cites {m[0]!r}, but docs/{page.name} has no '## {n}.' section")
        if m["trap"] is not None:
            items = re.findall(r"^(\d+)\. ", sections.get(int(m["first"]), ""), flags=re.MULTILINE)
            if m["trap"] not in items:
                problems.append(f"{where}: cites {m[0]!r}, but that section has no item {m['trap']}")
    assert not problems, "\n".join(problems)


def test_docs_index_names_every_page() -> None:
    index = (DOCS / "README.md").read_text(encoding="utf-8")
    for path in DOCS.iterdir():
        if path.name != "README.md" and path.is_file():
            assert path.name in index, f"docs/README.md does not say what docs/{path.name} is"


def test_tuning_index_has_a_row_for_every_run_folder() -> None:
    readme = (TUNING / "README.md").read_text(encoding="utf-8")
    runs = {p.name for p in TUNING.iterdir() if p.is_dir() and p.name != "params"}
    rows = [line for line in readme.splitlines() if line.startswith("| `")]
    listed = {name for row in rows for name in re.findall(r"`([a-z0-9_]+)`", row.split("|")[1])}
    assert runs == listed, f"runs without a row: {runs - listed}; rows without a folder: {listed - runs}"


def test_every_cited_tuning_anchor_exists() -> None:
    readme = (TUNING / "README.md").read_text(encoding="utf-8")
    anchors = {_slug(h) for h in re.findall(r"^#+ (.+)$", readme, flags=re.MULTILINE)}
    cited = [("results/tuning/README.md", a) for a in re.findall(r"\]\(#([a-z0-9-]+)\)", readme)]
    for path in _source_files():
        for anchor in TUNING_ANCHOR.findall(path.read_text(encoding="utf-8")):
            cited.append((str(path.relative_to(ROOT)), anchor))
    assert len(cited) > 5
    missing = [f"{where}: #{a}" for where, a in cited if a not in anchors]
    assert not missing, f"anchors not in results/tuning/README.md: {missing}"


@pytest.mark.parametrize("params", sorted(p.name for p in (TUNING / "params").glob("*.yaml")))
def test_tuning_params_files_load(params: str) -> None:
    cfg = load_config(TUNING / "params" / params)
    shipped = load_config()
    assert cfg != shipped, f"results/tuning/params/{params} changes nothing"
