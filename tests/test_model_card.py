"""The model card `liam train` writes.

Metadata a Hub user filters on, and a usage snippet that runs as written (from the saved folder, through
remote code) for models with and without frames and maps.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest
from huggingface_hub import ModelCard
from training_utils import synthetic_root, tiny_train_config

from liam_hf.training.trainer import train


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return synthetic_root(tmp_path_factory)


@pytest.mark.parametrize(
    "model",
    [
        {"use_images": True, "use_map": False},
        {"use_images": False, "use_map": True},
    ],
    ids=["frames", "no-frames-map"],
)
def test_trained_model_card_snippet_runs_as_written(synth, tmp_path, model):
    out = train(tiny_train_config(synth, tmp_path / "run", max_steps=1, model=model))
    card = ModelCard.load(out / "README.md")
    assert card.data.pipeline_tag == "robotics" and card.data.library_name == "transformers"
    for section in ("## Usage", "## Training hyperparameters", "## Limitations", "## Citation"):
        assert section in card.text, section
    assert str(synth) not in card.content, "a local data path must not be published in the card"
    snippet = re.search(r"## Usage\n\n```python\n(.*?)```", card.text, flags=re.DOTALL).group(1)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", snippet],
        cwd=out,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "torch.Size([1, 3, 14])" in proc.stdout


def test_card_names_a_hub_dataset_never_a_local_path(synth, tmp_path, monkeypatch):
    import huggingface_hub

    from liam_hf.commands.configs import PushConfig
    from liam_hf.commands.push import push
    from liam_hf.data.parquet import build_alfred_parquet

    model = {"use_images": False, "use_map": False}
    local = train(tiny_train_config(synth, tmp_path / "local", max_steps=1, model=model))
    assert ModelCard.load(local / "README.md").data.datasets is None  # a local folder is never named
    shards = tmp_path / "shards"
    build_alfred_parquet(synth, shards, splits=("train",), num_shards=1)

    def snapshot_download(repo_id: str, repo_type: str, allow_patterns: list[str]) -> str:
        assert (repo_id, repo_type) == ("someone/alfred-synthetic", "dataset")
        return str(shards)

    monkeypatch.setattr(huggingface_hub, "snapshot_download", snapshot_download)
    hub = train(tiny_train_config("someone/alfred-synthetic", tmp_path / "hub", max_steps=1, model=model))
    assert ModelCard.load(hub / "README.md").data.datasets == ["someone/alfred-synthetic"]
    pushed = push(
        PushConfig(model_path=str(hub), repo_id="u/tiny", dry_run=True, dry_run_dir=str(tmp_path / "p"))
    )
    assert ModelCard.load(pushed / "README.md").data.datasets == ["someone/alfred-synthetic"]  # kept by push
