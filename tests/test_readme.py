"""The README's Quick start and Data snippets, run as they stand (so the README cannot rot).

Extracted from README.md, each in a fresh interpreter, in an empty folder, offline.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_snippet(section: str) -> str:
    """The first ```python block under the README heading `## <section>`."""
    text = README.read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(section)}\n(.*?)(?=^## )", text, flags=re.DOTALL | re.MULTILINE)
    assert match, f"README.md has no '## {section}' section"
    code = re.search(r"^```python\n(.*?)^```", match.group(1), flags=re.DOTALL | re.MULTILINE)
    assert code, f"README.md section '{section}' has no python block"
    return code.group(1)


@pytest.mark.parametrize("section", ["Quick start", "Data"])
def test_readme_snippet_runs_as_written(section, tmp_path):
    script = tmp_path / "snippet.py"
    script.write_text(readme_snippet(section), encoding="utf-8")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert proc.returncode == 0, f"README '{section}' snippet failed:\n{proc.stderr[-3000:]}"
    assert proc.stdout.strip(), "the snippet prints what it shows"
