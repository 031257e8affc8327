"""Remote code: a saved folder loads with `trust_remote_code=True` where liam_hf cannot be imported.

From a directory and from a repo id in a Hugging Face cache (HF_HUB_OFFLINE=1), and gives the same processor
outputs and logits as the original objects.
"""

from __future__ import annotations

import ast
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import torch
from liam_hf.modeling.modeling_liam import LiamForActionPrediction
from liam_hf.processing.processing_liam import LiamProcessor
from test_hub import tiny_config, tiny_episodes

from liam_hf import hub

#: What the copied files may import (docs/design.md 3); the standard library aside.
ALLOWED_IMPORTS = {"numpy", "torch", "transformers", "open_clip", "PIL", "safetensors"}

LOADER = r"""
import pickle, sys
import torch

try:
    import liam_hf  # noqa: F401
except ImportError as exc:
    print("liam_hf is not importable here:", exc)
else:
    sys.exit("liam_hf was importable: the test environment does not hide it")

from transformers import AutoModel, AutoProcessor

torch.set_num_threads(int(sys.argv[1]))
episodes_path, out_path, *sources = sys.argv[2:]
with open(episodes_path, "rb") as f:
    episodes = pickle.load(f)
results = {}
for source in sources:
    processor = AutoProcessor.from_pretrained(source, trust_remote_code=True)
    model = AutoModel.from_pretrained(source, trust_remote_code=True).eval()
    batch = processor(**episodes)
    with torch.no_grad():
        out = model(**batch)
        text = model.get_text_features(processor.encode_text(["pick up the apple", "turn left"]))
    results[source] = {
        "batch": {k: v for k, v in batch.items()},
        "action_logits": out.action_logits,
        "object_logits": out.object_logits,
        "text_features": text,
        "modules": (type(model).__module__, type(processor).__module__),
    }
    # the step-by-step API ships with the model: two episodes in lockstep, the model left in train mode
    model.train()
    text = processor(instructions=episodes["instructions"], return_tensors="pt")
    stepping = model.start_episode(text["input_ids"], text.get("text_attention_mask"))
    steps = []
    for t in range(2):  # teacher-forced: a_0 from the batch at step 1
        previous = batch["action_ids"][:, t - 1] if t else None
        out = model.step(stepping, pixel_values=batch["pixel_values"][:, t], maps=batch["maps"][:, t],
                         previous_action_ids=previous)
        steps.append(out.action_logits)
    results[source]["step_logits"] = torch.stack(steps, 1)
    results[source]["still_training"] = model.training
torch.save(results, out_path)
"""


def _hidden_liam_env(tmp_path: Path) -> dict[str, str]:
    """An environment whose first path entry shadows liam_hf with a package that raises ImportError."""
    shadow = tmp_path / "shadow" / "liam_hf"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text('raise ImportError("liam_hf is hidden for the remote-code test")\n')
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(shadow.parent),
        HF_HOME=str(tmp_path / "hf_home"),
        HF_HUB_OFFLINE="1",
        TRANSFORMERS_OFFLINE="1",
        PYTHONNOUSERSITE="1",
    )
    env.pop("HF_HUB_CACHE", None)
    env.pop("HF_MODULES_CACHE", None)
    return env


def _cache_snapshot(folder: Path, hf_home: Path, repo_id: str, sha: str = "a" * 40) -> None:
    """Lay `folder` out as a Hub download: hub/models--org--name/snapshots/<sha>/ + refs/main."""
    repo_dir = hf_home / "hub" / ("models--" + repo_id.replace("/", "--"))
    shutil.copytree(folder, repo_dir / "snapshots" / sha)
    (repo_dir / "refs").mkdir(parents=True)
    (repo_dir / "refs" / "main").write_text(sha)


def test_remote_code_loads_without_liam_hf(tmp_path):
    torch.manual_seed(0)
    model = LiamForActionPrediction(tiny_config()).eval()
    processor = LiamProcessor.from_config(model.config)
    folder = hub.save_model_folder(model, processor, tmp_path / "model")
    env = _hidden_liam_env(tmp_path)
    repo_id = "liam-test/tiny-liam"
    _cache_snapshot(folder, Path(env["HF_HOME"]), repo_id)

    episodes = tiny_episodes(seed=3)
    with open(tmp_path / "episodes.pkl", "wb") as f:
        pickle.dump(episodes, f)
    (tmp_path / "loader.py").write_text(LOADER)
    out_path = tmp_path / "out.pt"
    proc = subprocess.run(
        [
            sys.executable,
            str(tmp_path / "loader.py"),
            str(torch.get_num_threads()),
            str(tmp_path / "episodes.pkl"),
            str(out_path),
            str(folder),
            repo_id,
        ],
        check=False,
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "liam_hf is not importable here" in proc.stdout

    expected_batch = processor(**episodes)
    with torch.no_grad():
        expected = model(**expected_batch)
        expected_text = model.get_text_features(processor.encode_text(["pick up the apple", "turn left"]))
    results = torch.load(out_path, weights_only=False)
    for source in (str(folder), repo_id):
        got = results[source]
        assert all(m.startswith("transformers_modules") for m in got["modules"]), got["modules"]
        assert set(got["batch"]) == set(expected_batch)
        for key, value in expected_batch.items():
            assert torch.equal(got["batch"][key], value), (source, key)
        torch.testing.assert_close(got["action_logits"], expected.action_logits, rtol=0, atol=1e-6)
        torch.testing.assert_close(got["object_logits"], expected.object_logits, rtol=0, atol=1e-6)
        torch.testing.assert_close(got["text_features"], expected_text, rtol=0, atol=1e-6)
        assert got["still_training"]  # stepping ran in eval mode and left the mode alone
        torch.testing.assert_close(got["step_logits"], expected.action_logits[:, :2], rtol=0, atol=1e-4)


def test_copied_files_import_only_the_allowed_packages(tmp_path):
    torch.manual_seed(0)
    model = LiamForActionPrediction(tiny_config()).eval()
    folder = hub.save_model_folder(model, LiamProcessor.from_config(model.config), tmp_path / "model")
    stdlib = set(sys.stdlib_module_names)
    for name in hub.REMOTE_CODE_FILES:
        tree = ast.parse((folder / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                roots = [alias.name.split(".")[0] for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: must be another copied file
                    assert f"{node.module}.py" in hub.REMOTE_CODE_FILES, (name, node.module)
                    continue
                roots = [node.module.split(".")[0]]
            else:
                continue
            for root in roots:
                assert root in ALLOWED_IMPORTS or root in stdlib, f"{name} imports {root}"
