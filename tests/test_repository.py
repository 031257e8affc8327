"""Repository rules that are checked, not trusted.

Shipped files cite the package's own docs/design.md (never a document the repository does not contain), every
cited section exists, no function outside tests grows past 80 lines, and ruff's rule sets hold everywhere.
"""

from __future__ import annotations

import ast
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80
#: Functions still over the limit, in files other helpers are splitting (issue 16 item 4). Each entry
#: must still be too long (so a split function leaves this list) and no new one may join it.
KNOWN_LONG_FUNCTIONS: set[str] = set()


def _tracked(*patterns: str) -> list[Path]:
    out = subprocess.run(["git", "ls-files", *patterns], cwd=REPO, capture_output=True, text=True, check=True)
    return [REPO / f for f in out.stdout.split() if not (REPO / f).is_symlink() and (REPO / f).is_file()]


def _shipped() -> list[Path]:
    files = _tracked("*.py", "*.md", "*.yaml", "*.toml")
    return [f for f in files if f.relative_to(REPO).parts[0] != "tests"]


def test_nothing_shipped_cites_documents_the_repository_does_not_contain():
    bad = [
        f"{f.relative_to(REPO)}:{i}"
        for f in _shipped()
        for i, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1)
        if re.search(r"\bDESIGN\b|DESIGN\.md|liam\.tex", line)
    ]
    assert not bad, f"cite docs/design.md instead: {bad}"


def test_every_cited_design_section_exists():
    design = (REPO / "docs" / "design.md").read_text(encoding="utf-8")
    sections = set(re.findall(r"^#{2,3} (\d(?:\.\d)?)[. ]", design, flags=re.M))
    cited = {}
    for f in _tracked("*.py", "*.md", "*.yaml"):
        for number in re.findall(r"design\.md (\d(?:\.\d)?)", f.read_text(encoding="utf-8")):
            cited.setdefault(number, f.relative_to(REPO))
    missing = {n: str(f) for n, f in cited.items() if n not in sections}
    assert cited and not missing, f"cited sections not in docs/design.md: {missing}"


def _long_functions() -> dict[str, int]:
    found = {}
    for f in _tracked("*.py"):
        rel = f.relative_to(REPO)
        if rel.parts[0] == "tests":
            continue
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    found[f"{rel}::{node.name}"] = length
    return found


def test_no_function_outside_tests_exceeds_80_lines():
    found = _long_functions()
    new = {k: v for k, v in found.items() if k not in KNOWN_LONG_FUNCTIONS}
    assert not new, f"functions over {MAX_FUNCTION_LINES} lines (split them into named steps): {new}"
    fixed = KNOWN_LONG_FUNCTIONS - set(found)
    assert not fixed, f"{sorted(fixed)} are short now: remove them from KNOWN_LONG_FUNCTIONS"


HAS_RUFF = importlib.util.find_spec("ruff") is not None


def _ruff(*args: str) -> subprocess.CompletedProcess:
    """`ruff ARGS --no-cache REPO` run from the repository root."""
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args, "--no-cache", str(REPO)],
        cwd=REPO,
        capture_output=True,
        text=True,
    )


@pytest.mark.skipif(not HAS_RUFF, reason="ruff is not installed (pip install -e .[dev])")
def test_ruff_check_is_clean():
    """`ruff check` with the rule sets pyproject.toml selects (F, E, W, I, B, D) finds nothing here."""
    proc = _ruff("check", "--output-format", "concise")
    assert proc.returncode == 0, f"ruff check found problems:\n{proc.stdout[-6000:]}{proc.stderr[-2000:]}"


@pytest.mark.skipif(not HAS_RUFF, reason="ruff is not installed (pip install -e .[dev])")
def test_ruff_format_is_clean():
    """Every Python file is as `ruff format` writes it (Markdown excluded in pyproject.toml)."""
    proc = _ruff("format", "--check")
    assert proc.returncode == 0, f"ruff format would change:\n{proc.stdout[-6000:]}{proc.stderr[-2000:]}"
