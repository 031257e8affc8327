"""`liam push`: a saved model + processor + model card (with the results table) to a Hub repo."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from liam_hf.commands.configs import PushConfig
from liam_hf.config_files import ConfigError

#: Episode animations a model card can show (`liam view --gif`), and how many at most.
MEDIA_SUFFIXES = (".gif", ".mp4")
MAX_GIFS = 8


def card_results(results: dict[str, Any]) -> dict[str, dict[str, float]]:
    """{split: {metric: percent}} for the card's metadata (model rows only; baselines go in the table)."""
    out: dict[str, dict[str, float]] = {}
    for split, r in results.items():
        if not isinstance(r, dict):
            continue
        metrics = {k: 100.0 * float(r[k]) for k in ("accuracy", "macro_f1") if k in r}
        for k, v in (r.get("matching") or {}).items():
            if k.endswith("_accuracy"):
                metrics[k] = 100.0 * float(v)
        if metrics:
            out[split] = metrics
    return out


def saved_card_datasets(model_path: str) -> list[str] | None:
    """Return the Hub datasets the saved card names (`liam train` names Hub data only, no local path)."""
    card = Path(model_path) / "README.md"
    if not card.is_file():
        return None
    from huggingface_hub import ModelCard

    return list(ModelCard.load(card).data.datasets or []) or None


def push(cfg: PushConfig) -> Any:
    """Upload (or with dry_run, write to cfg.dry_run_dir) the folder for `cfg.model_path`."""
    from liam_hf.evaluation.report import results_table
    from liam_hf.hub import push_to_hub
    from liam_hf.loading import load_model

    if not cfg.model_path:
        raise ConfigError("model_path is not set")
    if not cfg.repo_id:
        raise ConfigError("repo_id is not set (e.g. --repo_id user/liam-vit-b-32)")
    bad = [g for g in cfg.gifs if not Path(g).is_file() or Path(g).suffix.lower() not in MEDIA_SUFFIXES]
    if bad:
        raise ConfigError(f"gifs: {bad[0]} is not an existing {' / '.join(MEDIA_SUFFIXES)} file")
    if len(cfg.gifs) > MAX_GIFS:
        raise ConfigError(f"gifs: at most {MAX_GIFS} animations fit a model card, got {len(cfg.gifs)}")
    _, model, processor, train_cfg = load_model(cfg.model_path)
    results = table = None
    if cfg.results:
        path = Path(cfg.results)
        if not path.is_file():
            raise ConfigError(f"results file not found: {path}")
        raw = json.loads(path.read_text(encoding="utf-8"))
        results = card_results(raw)
        table = results_table(raw)
    out = push_to_hub(
        model,
        processor,
        cfg.repo_id,
        results,
        dry_run_dir=cfg.dry_run_dir if cfg.dry_run else None,
        commit_message=cfg.commit_message,
        private=cfg.private,
        results_table=table,
        training_config=train_cfg,
        attachments=cfg.gifs,
        datasets=saved_card_datasets(cfg.model_path),
    )
    print(f"wrote {out}" if cfg.dry_run else f"pushed to {cfg.repo_id}: {out}")
    return out
