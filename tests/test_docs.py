"""The documentation stays true: the tests ``docs/paper-notes.md`` names exist, and no file of
the repository points at a path outside it (a clone has nothing beside it)."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
NOTES = REPO / "docs" / "paper-notes.md"


def _test_functions(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}


def test_every_test_the_paper_notes_name_exists():
    # "`test_flow.py::test_a`, `::test_b`": a bare "::name" belongs to the file named before it.
    text = NOTES.read_text(encoding="utf-8")
    refs, current = [], None
    for file, name in re.findall(r"`(test_\w+\.py)?::(test_\w+)`", text):
        current = file or current
        refs.append((current, name))
    assert len(refs) >= 30, "the notes name the tests that show each point"
    missing = [
        f"{file}::{name}"
        for file, name in refs
        if file is None or name not in _test_functions(REPO / "tests" / file)
    ]
    assert not missing, f"docs/paper-notes.md names tests that do not exist: {missing}"
    for number in range(1, 19):
        assert f"**{number}. " in text, f"paper note {number} is missing"


def test_no_file_points_outside_the_repository():
    files = subprocess.run(
        ["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    outside = re.compile(r"\.\./shared|shared/(paper|reference)|NOTES\.md|NOTES (point )?\d")
    hits = []
    for name in files:
        path = REPO / name
        if path.suffix not in {".py", ".md", ".yaml", ".yml", ".toml", ".cfg", ".txt", ""}:
            continue
        if not path.is_file() or path.name == "test_docs.py":
            continue
        for k, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines()):
            if outside.search(line):
                hits.append(f"{name}:{k + 1}: {line.strip()}")
    assert not hits, "paths outside the repository:\n" + "\n".join(hits)
