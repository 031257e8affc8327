"""The layering of docs/architecture.md, read from the source with `ast` (function-level imports included).

Each module of the package belongs to a layer; a layer may import only the layers listed for it. The
remote-code folders (modeling/, processing/) import nothing of liam_hf and only the third-party packages a
Hub user has.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: The layers below training and evaluation: what both may import.
_BELOW_TRAINING = {
    "modeling", "processing", "precision", "packed_linear", "data", "synthetic", "config_files", "loading",
    "agent",
}  # fmt: skip
#: layer -> the liam_hf layers it may import (itself always allowed). docs/architecture.md explains each.
ALLOWED: dict[str, set[str]] = {
    "modeling": set(),
    "processing": set(),
    "precision": set(),
    "packed_linear": {"modeling"},
    "data": {"processing"},
    "synthetic": {"processing", "data"},
    "config_files": {"modeling"},
    "loading": {"modeling", "processing"},
    "agent": {"modeling", "processing", "precision", "packed_linear"},
    "hub": {"modeling", "processing"},
    "package": {"agent", "hub", "modeling", "processing"},
    "training": _BELOW_TRAINING | {"hub"},
    "evaluation": set(_BELOW_TRAINING),
    "viewer": {"modeling", "processing", "data", "synthetic", "config_files", "loading", "evaluation"},
    "commands": _BELOW_TRAINING | {"hub", "training", "evaluation", "viewer"},
}

#: Third-party top-level packages the remote-code files may import (what `trust_remote_code` users have).
REMOTE_CODE_IMPORTS = {"torch", "transformers", "open_clip", "numpy", "PIL", "safetensors", "huggingface_hub"}


def layer_of(module: str) -> str:
    """The layer of a dotted liam_hf module name."""
    parts = module.split(".")
    if parts == ["liam_hf"]:
        return "package"
    head = parts[1]
    if head == "train":  # `python -m liam_hf.train`, the launcher entry point of the commands
        return "commands"
    if head not in ALLOWED:
        raise AssertionError(
            f"{module}: no layer in tests/test_architecture.py ALLOWED; add it and document it"
        )
    return head


def package_modules() -> dict[str, Path]:
    """Dotted module name -> file, for liam_hf/ and the remote-code folders."""
    out: dict[str, Path] = {}
    for root, prefix in (
        (REPO / "liam_hf", "liam_hf"),
        (REPO / "modeling", "liam_hf.modeling"),
        (REPO / "processing", "liam_hf.processing"),
    ):
        for file in sorted(root.rglob("*.py")):
            rel = file.relative_to(root).with_suffix("").parts
            name = ".".join((prefix, *rel))
            out[name.removesuffix(".__init__")] = file
    return out


def imports_of(module: str, file: Path) -> list[tuple[str, int]]:
    """(absolute module name, line) of every import in `file`, relative imports resolved."""
    tree = ast.parse(file.read_text(encoding="utf-8"), filename=str(file))
    package = module if file.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[str, int]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((name, node.lineno))
    return found


MODULES = package_modules()


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_follow_the_layering(module):
    file = MODULES[module]
    layer = layer_of(module)
    allowed = ALLOWED[layer] | {layer}
    for name, line in imports_of(module, file):
        if name.split(".")[0] != "liam_hf":
            continue
        target = layer_of(name)
        assert target in allowed, (
            f"{file.relative_to(REPO)}:{line}: layer {layer!r} imports {name} (layer {target!r}); {layer!r} "
            f"may import {sorted(allowed)} (docs/architecture.md)"
        )


@pytest.mark.parametrize("module", sorted(m for m in MODULES if layer_of(m) in ("modeling", "processing")))
def test_remote_code_imports_only_what_a_hub_user_has(module):
    file = MODULES[module]
    source = file.read_text(encoding="utf-8")
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            continue
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else None
        if isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
        for name in names or []:
            top = name.split(".")[0]
            assert top in REMOTE_CODE_IMPORTS or top in sys.stdlib_module_names or top == "__future__", (
                f"{file.relative_to(REPO)}:{node.lineno}: remote-code file imports {name}; it may import "
                f"only the standard library, {sorted(REMOTE_CODE_IMPORTS)} and its own folder (relative)"
            )


def test_every_layer_is_documented():
    doc = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")
    missing = [layer for layer in ALLOWED if f"`{layer}`" not in doc]
    assert not missing, f"docs/architecture.md does not describe the layers {missing}"
