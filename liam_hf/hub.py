"""Hugging Face Hub plumbing (docs/design.md 3).

Auto* registration, the remote-code folder, the model card, push.

`save_model_folder` writes what a Hub repo holds: safetensors weights, `config.json` with an `auto_map`,
the remote code (`configuration_liam.py`, `modeling_liam.py`, `processing_liam.py`) beside them, the
processor files and a generated `README.md`. `push_to_hub` uploads that folder in one commit;
`dry_run_dir` only writes it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

#: auto_map of a saved LIAM config: both model classes live in modeling_liam.py.
MODEL_AUTO_MAP: dict[str, str] = {
    "AutoConfig": "configuration_liam.LiamConfig",
    "AutoModel": "modeling_liam.LiamForActionPrediction",
    "AutoModelForPreTraining": "modeling_liam.LiamForContrastivePretraining",
}
PROCESSOR_AUTO_MAP: dict[str, str] = {"AutoProcessor": "processing_liam.LiamProcessor"}
#: Folder of a saved repo holding the episode animations its card shows.
MEDIA_DIR = "media"
REMOTE_CODE_FILES: tuple[str, ...] = (
    "configuration_liam.py",
    "modeling_liam.py",
    "processing_liam.py",
    "vocabulary_liam.py",
)

DEFAULT_TAGS: tuple[str, ...] = (
    "liam",
    "alfred",
    "embodied-ai",
    "vision-language",
    "open_clip",
    "custom_code",
)
DEFAULT_METRICS: tuple[str, ...] = ("accuracy", "f1")

#: results keys -> (model-index metric type, display name).
_METRIC_NAMES: dict[str, tuple[str, str]] = {
    "accuracy": ("accuracy", "Accuracy"),
    "macro_f1": ("f1", "Macro-F1 (13 real classes)"),
    "f1": ("f1", "Macro-F1 (13 real classes)"),
    "i2a_accuracy": ("accuracy", "I2A matching accuracy"),
    "t2i_accuracy": ("accuracy", "T2I matching accuracy"),
}


_registered = False


def register_auto_classes() -> None:
    """Register LIAM with AutoConfig / AutoModel / AutoModelForPreTraining / AutoProcessor.

    Then `AutoModel.from_pretrained(folder)` works without `trust_remote_code` where liam_hf is installed.
    """
    global _registered
    if _registered:
        return
    from transformers import AutoConfig, AutoModel, AutoModelForPreTraining, AutoProcessor

    from liam_hf.modeling.configuration_liam import LiamConfig
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction, LiamForContrastivePretraining
    from liam_hf.processing.processing_liam import LiamProcessor

    AutoConfig.register(LiamConfig.model_type, LiamConfig, exist_ok=True)
    AutoModel.register(LiamConfig, LiamForActionPrediction, exist_ok=True)
    AutoModelForPreTraining.register(LiamConfig, LiamForContrastivePretraining, exist_ok=True)
    AutoProcessor.register(LiamConfig, LiamProcessor, exist_ok=True)
    _registered = True


def _config_summary(config: Any) -> list[tuple[str, Any]]:
    fields = [
        ("CLIP backbone (open_clip)", "clip_model_name"),
        ("CLIP weights", "clip_pretrained"),
        ("language granularity", "language_granularity"),
        ("semantic map", "use_map"),
        ("map channels", "map_channels"),
        ("frames", "use_images"),
        ("fusion layers", "num_hidden_layers"),
        ("hidden size", "hidden_size"),
        ("attention heads", "num_attention_heads"),
        ("previous actions attended", "num_input_actions"),
        ("pre-training stage", "pretraining_stage"),
    ]
    rows = []
    for label, attr in fields:
        if hasattr(config, attr):
            value = getattr(config, attr)
            if attr == "clip_pretrained" and not value:
                value = "random initialisation (no pretrained tag)"
            if attr == "num_input_actions" and value == 0:
                value = "all"
            rows.append((label, value))
    return rows


def _results_rows(results: Mapping[str, Mapping[str, float]] | None) -> list[tuple[str, str, float]]:
    rows = []
    for split, metrics in (results or {}).items():
        if not isinstance(metrics, Mapping):
            raise TypeError(
                f"results[{split!r}] must map metric names to numbers (e.g. {{'accuracy': 78.1, 'macro_f1': "
                f"70.2}}), got {type(metrics).__name__}"
            )
        for metric, value in metrics.items():
            try:
                rows.append((str(split), str(metric), float(value)))
            except (TypeError, ValueError):
                raise TypeError(f"results[{split!r}][{metric!r}] must be a number, got {value!r}") from None
    return rows


CITATION = """```bibtex
@misc{wang_liam,
  title  = {{LIAM}: Multimodal Transformer for Language Instructions, Images, Actions and Semantic Maps},
  author = {Wang, Yihao and Memmesheimer, Raphael and Behnke, Sven},
  note   = {University of Bonn, https://github.com/AIS-Bonn/LIAM}
}
@inproceedings{shridhar2020alfred,
  title     = {{ALFRED}: A Benchmark for Interpreting Grounded Instructions for Everyday Tasks},
  author    = {Shridhar, Mohit and Thomason, Jesse and Gordon, Daniel and Bisk, Yonatan and Han, Winson and
               Mottaghi, Roozbeh and Zettlemoyer, Luke and Fox, Dieter},
  booktitle = {IEEE/CVF Conference on Computer Vision and Pattern Recognition (CVPR)},
  year      = {2020}
}
```"""

LIMITATIONS = (
    (
        "- Evaluated teacher-forced (the expert's previous actions fed in), the paper's protocol; "
        "closed-loop success in a simulator is a different, harder measure."
    ),
    (
        "- Object classes are predicted, not segmentation masks: ALFRED's leaderboard needs a mask per "
        "interaction, which this model does not produce."
    ),
    (
        "- Semantic maps are rasterised from the trajectory metadata (start pose, object positions, "
        "actions), not from depth; a deployed robot needs its own mapping."
    ),
    (
        "- The CLIP towers are frozen in end-to-end training; without pretrained CLIP weights (a random-init "
        "backbone) language and frames carry much less meaning."
    ),
)

#: training-config keys shown under "Training hyperparameters"
_HYPERPARAMETERS: tuple[str, ...] = (
    "stage",
    "learning_rate",
    "min_learning_rate",
    "weight_decay",
    "warmup_steps",
    "batch_size",
    "gradient_accumulation_steps",
    "num_epochs",
    "max_steps",
    "max_grad_norm",
    "mixed_precision",
    "annotations",
    "max_frames",
    "map_object_classes",
    "seed",
)


def make_model_card(
    config: Any,
    results: Mapping[str, Mapping[str, float]] | None = None,
    *,
    repo_id: str | None = None,
    model_name: str | None = None,
    datasets: Sequence[str] | None = None,
    tags: Iterable[str] | None = None,
    license: str = "mit",
    pretraining: bool = False,
    description: str | None = None,
    results_table: str | None = None,
    training_config: Mapping[str, Any] | None = None,
    media: Sequence[str] = (),
) -> str:
    """The README.md of a LIAM repo: YAML metadata and the sections a Hub user looks for.

    `pretraining=True` describes a `LiamForContrastivePretraining` checkpoint. `results` maps an evaluation
    split to its metrics, e.g. `{"valid_seen": {"accuracy": 78.1, "macro_f1": 70.2}}` (macro-F1 over the 13
    real classes); `results_table` (Markdown, e.g. the evaluation's table with the baselines) replaces the
    card's own table of `results`. `training_config` (the saved `training_config.json`) fills the
    hyperparameters. The usage snippet runs as written for this model's inputs (frames, map channels).
    `media`: paths in the repo of episode animations (`liam view --gif`), shown in an Episodes section.
    """
    from huggingface_hub import ModelCard

    backbone = getattr(config, "clip_model_name", None) or "open_clip"
    name = model_name or (repo_id.split("/")[-1] if repo_id else f"LIAM ({backbone})")
    rows = _results_rows(results)
    card_data = _card_data(name, backbone, rows, datasets, tags, license, pretraining)
    lines = [f"# {name}", "", description or _description(config, pretraining)]
    lines += ["", "## Configuration", "", "| setting | value |", "|---|---|"]
    lines += [f"| {label} | {value} |" for label, value in _config_summary(config)]
    lines += _usage_section(config, repo_id, pretraining)
    lines += _results_section(rows, results_table)
    lines += _hyperparameters_section(training_config)
    if media:
        lines += [
            "",
            "## Episodes",
            "",
            "Episodes drawn by `liam view --gif` (frame, semantic map, actions):",
            "",
        ]
        lines += [f"![{Path(m).stem}]({m})" for m in media]
    lines += ["", "## Limitations", "", *LIMITATIONS]
    lines += ["", "## Data", "", _DATA_NOTE, "", "## Citation", "", CITATION, ""]
    return str(ModelCard(f"---\n{card_data.to_yaml()}\n---\n\n" + "\n".join(lines)))


_DATA_NOTE = (
    "ALFRED (Shridhar et al., CVPR 2020), MIT License: instructions, expert low-level actions and scene "
    "metadata. Semantic maps are rasterised from the trajectory metadata (no simulator)."
)


def _card_data(
    name: str,
    backbone: str,
    rows: list[tuple[str, str, float]],
    datasets: Sequence[str] | None,
    tags: Iterable[str] | None,
    license: str,
    pretraining: bool,
) -> Any:
    """The card's YAML metadata: library, pipeline tag, license, tags, datasets, metrics, model-index."""
    from huggingface_hub import EvalResult, ModelCardData

    task = "contrastive-pretraining" if pretraining else "action-prediction"
    task_name = (
        "LIAM contrastive pre-training (matching accuracy)"
        if pretraining
        else "ALFRED action prediction (teacher-forced, per step)"
    )
    eval_results = [
        EvalResult(
            task_type=task,
            task_name=task_name,
            dataset_type="alfred",
            dataset_name=f"ALFRED {split}",
            dataset_split=split,
            metric_type=_METRIC_NAMES.get(metric, (metric, metric))[0],
            metric_name=_METRIC_NAMES.get(metric, (metric, metric))[1],
            metric_value=value,
        )
        for split, metric, value in rows
    ]
    return ModelCardData(
        library_name="transformers",
        pipeline_tag="robotics",
        license=license,
        tags=list(dict.fromkeys([*DEFAULT_TAGS, *(tags or []), f"backbone:{backbone}"])),
        datasets=list(datasets) if datasets else None,
        metrics=list(DEFAULT_METRICS),
        model_name=name if eval_results else None,
        eval_results=eval_results or None,
    )


def _description(config: Any, pretraining: bool) -> str:
    text = (
        "LIAM is a multimodal Transformer for ALFRED: it predicts the next low-level action (and its target "
        "object and the goal progress) of an embodied agent from the instruction, egocentric frames, the "
        "previous actions and a semantic map. Language and frames are encoded by CLIP (open_clip), then "
        "fused by a causal Transformer encoder."
    )
    if pretraining:
        stage = getattr(config, "pretraining_stage", "image-action")
        text += (
            f"\n\nThis is a contrastive pre-training checkpoint (stage `{stage}`): its CLIP towers and "
            "action embedding initialise an action-prediction model with "
            "`LiamForActionPrediction.from_pretraining(path)`."
        )
    if str(getattr(config, "clip_model_name", "")).startswith("MobileCLIP"):
        text += (
            "\n\nThe paper's MobileCLIP-S0 has no open_clip config; this model uses the nearest one "
            f"open_clip ships ({config.clip_model_name})."
        )
    return text


def usage_snippet(config: Any, source: str, pretraining: bool = False) -> str:
    """Python that loads this model through remote code and runs it on a dummy 3-step episode (as written)."""
    auto_class = "AutoModelForPreTraining" if pretraining else "AutoModel"
    use_images = pretraining or getattr(config, "use_images", True)
    use_map = not pretraining and getattr(config, "use_map", False)
    code = [
        "import numpy as np",
        "from PIL import Image",
        f"from transformers import AutoProcessor, {auto_class}",
        "",
        f'model = {auto_class}.from_pretrained("{source}", trust_remote_code=True).eval()',
        f'processor = AutoProcessor.from_pretrained("{source}", trust_remote_code=True)',
        'instruction = ["Put a clean mug in the coffee machine.", "Turn left and go to the sink.", "Pick up '
        'the mug."]',
        'actions = ["RotateLeft_90", "MoveAhead_25", "<<stop>>"]',
    ]
    inputs = ["instructions=[instruction]", "actions=[actions]"]
    if use_images:
        code.append('frames = [Image.new("RGB", (300, 300)) for _ in actions]  # the egocentric frames')
        inputs.append("frames=[frames]")
    if use_map:
        channels = getattr(config, "map_channels", 4)
        code.append(
            f"maps = np.zeros((len(actions), {channels}, 240, 240), dtype=np.float32)  # (T, C, H, W) "
            "semantic maps"
        )
        inputs.append("maps=[maps]")
    code.append(f'batch = processor({", ".join(inputs)}, return_tensors="pt")')
    code.append("out = model(**batch)")
    code.append("print(out.loss)" if pretraining else "print(out.action_logits.shape)  # (1, 3, 14)")
    return "\n".join(code)


def _usage_section(config: Any, repo_id: str | None, pretraining: bool) -> list[str]:
    source = repo_id or "."  # a card saved in a local folder loads from that folder
    return [
        "",
        "## Usage",
        "",
        "```python",
        usage_snippet(config, source, pretraining),
        "```",
        "",
        (
            "The remote code (`configuration_liam.py`, `modeling_liam.py`, `processing_liam.py`) needs only "
            "torch, transformers, open_clip, numpy and Pillow; `pip install liam-hf` gives the same classes "
            "without it."
        ),
    ]


def _results_section(rows: list[tuple[str, str, float]], results_table: str | None) -> list[str]:
    if not rows and not results_table:
        return []
    lines = ["", "## Results", ""]
    if results_table:
        lines.append(results_table.strip())
    else:
        lines += ["| split | metric | value |", "|---|---|---|"]
        lines += [f"| {split} | {_METRIC_NAMES.get(m, (m, m))[1]} | {v:.2f} |" for split, m, v in rows]
    lines += [
        "",
        (
            "Teacher-forced per-step action prediction (the true previous actions are fed in), padding "
            "ignored. F1 is macro-F1: the mean of the per-class F1 over the 13 real classes (12 actions and "
            "`<<stop>>`) that occur in the ground truth or the predictions. The paper does not say how its "
            "F1 averages, so compare F1 with its Table 2 with care."
        ),
    ]
    return lines


def _hyperparameters_section(training_config: Mapping[str, Any] | None) -> list[str]:
    if not training_config:
        return []
    rows = [(k, training_config[k]) for k in _HYPERPARAMETERS if training_config.get(k) not in (None, [], "")]
    source = training_config.get("data_source")
    if isinstance(source, str) and _is_hub_id(source):  # local paths are not published
        rows.insert(0, ("data_source", source))
    lines = ["", "## Training hyperparameters", "", "| setting | value |", "|---|---|"]
    return lines + [f"| {key} | {value} |" for key, value in rows]


def _is_hub_id(source: str) -> bool:
    parts = source.split("/")
    return len(parts) == 2 and all(p and not p.startswith(".") for p in parts) and not Path(source).exists()


def _write_folder(
    model: Any, processor: Any, directory: str | os.PathLike, card: str, safe_serialization: bool = True
) -> Path:
    register_auto_classes()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = model.config
    auto_map = dict(getattr(config, "auto_map", None) or {})
    config.auto_map = {**MODEL_AUTO_MAP, **auto_map}
    model.save_pretrained(directory, safe_serialization=safe_serialization)
    processor.save_pretrained(directory)
    (directory / "README.md").write_text(card, encoding="utf-8")
    missing = [
        f for f in (*REMOTE_CODE_FILES, "config.json", "model.safetensors") if not (directory / f).exists()
    ]
    if missing:
        raise RuntimeError(f"the saved folder {directory} lacks {missing}; the remote-code load would fail")
    return directory


def save_model_folder(
    model: Any,
    processor: Any | None,
    directory: str | os.PathLike,
    results: Mapping[str, Mapping[str, float]] | None = None,
    **card_kwargs: Any,
) -> Path:
    """Write a complete Hub folder.

    Weights (safetensors), config with auto_map, remote code, processor, README.md (and `attachments=[...]`:
    files copied under media/ and shown in the card). `processor=None` builds the matching `LiamProcessor`
    from the model's config.
    """
    if processor is None:
        from liam_hf.processing.processing_liam import LiamProcessor

        processor = LiamProcessor.from_config(model.config)
    card_kwargs.setdefault("pretraining", type(model).__name__ == "LiamForContrastivePretraining")
    attachments = [Path(p) for p in card_kwargs.pop("attachments", ())]
    media = [f"{MEDIA_DIR}/{p.name}" for p in attachments]
    card = make_model_card(model.config, results, media=media, **card_kwargs)
    folder = _write_folder(model, processor, directory, card)
    for path in attachments:  # the episode animations the card shows
        (folder / MEDIA_DIR).mkdir(exist_ok=True)
        shutil.copyfile(path, folder / MEDIA_DIR / path.name)
    return folder


def push_to_hub(
    model: Any,
    processor: Any | None,
    repo_id: str,
    results: Mapping[str, Mapping[str, float]] | None = None,
    *,
    dry_run_dir: str | os.PathLike | None = None,
    commit_message: str = "Upload LIAM model, processor and model card",
    private: bool | None = None,
    token: str | None = None,
    revision: str | None = None,
    create_pr: bool = False,
    **card_kwargs: Any,
) -> Any:
    """Upload model + processor + generated model card to `repo_id` in one commit (returns the CommitInfo).

    With `dry_run_dir`, only write the folder there (nothing is uploaded) and return its path.
    """
    if not isinstance(repo_id, str) or repo_id.count("/") > 1 or not repo_id.strip("/"):
        raise ValueError(f"repo_id must be 'name' or 'namespace/name', got {repo_id!r}")
    card_kwargs.setdefault("repo_id", repo_id)
    if dry_run_dir is not None:
        return save_model_folder(model, processor, dry_run_dir, results, **card_kwargs)

    from huggingface_hub import CommitOperationAdd, HfApi

    with tempfile.TemporaryDirectory(prefix="liam-push-") as tmp:
        folder = save_model_folder(model, processor, tmp, results, **card_kwargs)
        api = HfApi(token=token)
        repo_url = api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
        repo_id = getattr(repo_url, "repo_id", None) or repo_id
        operations = [
            CommitOperationAdd(path_in_repo=path.relative_to(folder).as_posix(), path_or_fileobj=str(path))
            for path in sorted(folder.rglob("*"))
            if path.is_file()
        ]
        return api.create_commit(
            repo_id=repo_id,
            repo_type="model",
            operations=operations,
            commit_message=commit_message,
            revision=revision,
            create_pr=create_pr,
        )
