"""Hugging Face Hub plumbing (DESIGN 3): Auto* registration, the remote-code folder, the model card, push.

`save_model_folder` writes what a Hub repo holds: safetensors weights, `config.json` with an `auto_map`,
the remote code (`configuration_liam.py`, `modeling_liam.py`, `processing_liam.py`) beside them, the
processor files and a generated `README.md`. `push_to_hub` uploads that folder in one commit;
`dry_run_dir` only writes it.
"""

from __future__ import annotations

import os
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
REMOTE_CODE_FILES: tuple[str, ...] = ("configuration_liam.py", "modeling_liam.py", "processing_liam.py")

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

_MAPS_LINE = "    maps=[semantic_maps],     # (T, C, H, W), H and W multiples of 60"

_registered = False


def register_auto_classes() -> None:
    """Register LIAM with AutoConfig / AutoModel / AutoModelForPreTraining / AutoProcessor, and mark the
    classes so that `save_pretrained` writes `auto_map` and copies their source files (remote code)."""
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
    LiamConfig.register_for_auto_class("AutoConfig")
    LiamForActionPrediction.register_for_auto_class("AutoModel")
    LiamForContrastivePretraining.register_for_auto_class("AutoModelForPreTraining")
    LiamProcessor.register_for_auto_class("AutoProcessor")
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
                f"results[{split!r}] must map metric names to numbers (e.g. {{'accuracy': 78.1, 'macro_f1': 70.2}}), "
                f"got {type(metrics).__name__}"
            )
        for metric, value in metrics.items():
            try:
                rows.append((str(split), str(metric), float(value)))
            except (TypeError, ValueError):
                raise TypeError(f"results[{split!r}][{metric!r}] must be a number, got {value!r}") from None
    return rows


def make_model_card(
    config: Any,
    results: Mapping[str, Mapping[str, float]] | None = None,
    *,
    repo_id: str | None = None,
    model_name: str | None = None,
    datasets: Sequence[str] | None = None,
    dataset_name: str = "ALFRED",
    dataset_type: str = "alfred",
    tags: Iterable[str] | None = None,
    license: str = "mit",
    task: str | None = None,
    pretraining: bool = False,
    description: str | None = None,
    results_table: str | None = None,
) -> str:
    """The README.md of a LIAM repo: YAML metadata (library_name, tags, datasets, metrics, model-index
    results when given) and a body with the configuration, usage and results.

    `pretraining=True` describes a `LiamForContrastivePretraining` checkpoint (its task and usage).
    `results` maps an evaluation split to its metrics, e.g. `{"valid_seen": {"accuracy": 78.1,
    "macro_f1": 70.2}}`; `macro_f1` / `f1` is the mean per-class F1 over the 13 real classes (DESIGN 5.3).
    `results_table` (Markdown, e.g. the evaluation's table with the baselines) replaces the card's own
    table of `results` in the Results section.
    """
    from huggingface_hub import EvalResult, ModelCard, ModelCardData

    backbone = getattr(config, "clip_model_name", None) or "open_clip"
    name = model_name or (repo_id.split("/")[-1] if repo_id else f"LIAM ({backbone})")
    rows = _results_rows(results)
    if pretraining:
        task = task or "contrastive-pretraining"
        task_name = "LIAM contrastive pre-training (matching accuracy, DESIGN 1.6-1.7)"
        auto_class, output_line = (
            "AutoModelForPreTraining",
            "out = model(**batch)          # out.loss, out.i2a_accuracy",
        )
    else:
        task = task or "action-prediction"
        task_name = "ALFRED action prediction (teacher-forced, per step)"
        auto_class, output_line = "AutoModel", "out = model(**batch)          # out.action_logits: (B, T, 14)"
    eval_results = [
        EvalResult(
            task_type=task,
            task_name=task_name,
            dataset_type=dataset_type,
            dataset_name=f"{dataset_name} {split}",
            dataset_split=split,
            metric_type=_METRIC_NAMES.get(metric, (metric, metric))[0],
            metric_name=_METRIC_NAMES.get(metric, (metric, metric))[1],
            metric_value=value,
        )
        for split, metric, value in rows
    ]
    all_tags = list(dict.fromkeys([*DEFAULT_TAGS, *(tags or []), f"backbone:{backbone}"]))
    card_data = ModelCardData(
        library_name="transformers",
        license=license,
        tags=all_tags,
        datasets=list(datasets) if datasets else None,
        metrics=list(DEFAULT_METRICS),
        model_name=name if eval_results else None,
        eval_results=eval_results or None,
    )

    lines = [f"# {name}", ""]
    lines.append(
        description
        or (
            "LIAM is a multimodal Transformer for ALFRED: it predicts the next low-level action (and its target "
            "object and the goal progress) of an embodied agent from the instruction, egocentric frames, the "
            "previous actions and a semantic map. Language and frames are encoded by CLIP (open_clip), then "
            "fused by a causal Transformer encoder."
        )
    )
    if pretraining:
        stage = getattr(config, "pretraining_stage", "image-action")
        lines += [
            "",
            (
                f"This is a contrastive pre-training checkpoint (stage `{stage}`): its CLIP towers and action "
                "embedding initialise an action-prediction model with "
                "`LiamForActionPrediction.from_pretraining(path)`."
            ),
        ]
    lines += ["", "## Configuration", "", "| setting | value |", "|---|---|"]
    lines += [f"| {label} | {value} |" for label, value in _config_summary(config)]
    if str(backbone).startswith("MobileCLIP"):
        lines += [
            "",
            (
                "The paper's MobileCLIP-S0 has no open_clip config; this model uses the nearest one open_clip "
                f"ships ({backbone})."
            ),
        ]
    lines += [
        "",
        "## Usage",
        "",
        "```python",
        f"from transformers import {auto_class}, AutoProcessor",
        "",
        f'model = {auto_class}.from_pretrained("{repo_id or "path/to/this/folder"}", trust_remote_code=True)',
        f'processor = AutoProcessor.from_pretrained("{repo_id or "path/to/this/folder"}", trust_remote_code=True)',
        "batch = processor(",
        '    instructions=[["Put a clean mug in the coffee machine.", "Turn left and go to the sink."]],',
        "    frames=[frames],          # one list of PIL images / HxWx3 uint8 arrays per episode",
        '    actions=[["MoveAhead", "RotateLeft", "<<stop>>"]],',
        *([_MAPS_LINE] if getattr(config, "use_map", True) else []),
        ")",
        output_line,
        "```",
        "",
        (
            "The remote code (`configuration_liam.py`, `modeling_liam.py`, `processing_liam.py`) needs only "
            "torch, transformers, open_clip, numpy and Pillow; `pip install liam-hf` gives the same classes "
            "without it."
        ),
    ]
    if rows or results_table:
        lines += ["", "## Results", ""]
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
                "`<<stop>>`) that occur in the ground truth or the predictions. The paper does not say how its F1 "
                "averages, so compare F1 with its Table 2 with care."
            ),
        ]
    lines += [
        "",
        "## Data",
        "",
        (
            "ALFRED (Shridhar et al., CVPR 2020), MIT License. Semantic maps are rasterised from the trajectory "
            "metadata (no simulator)."
        ),
        "",
    ]
    card = ModelCard(f"---\n{card_data.to_yaml()}\n---\n\n" + "\n".join(lines))
    return str(card)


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
    """Write a complete Hub folder: weights (safetensors), config with auto_map, remote code, processor,
    README.md. `processor=None` builds the matching `LiamProcessor` from the model's config."""
    if processor is None:
        from liam_hf.processing.processing_liam import LiamProcessor

        processor = LiamProcessor.from_config(model.config)
    card_kwargs.setdefault("pretraining", type(model).__name__ == "LiamForContrastivePretraining")
    card = make_model_card(model.config, results, **card_kwargs)
    return _write_folder(model, processor, directory, card)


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
