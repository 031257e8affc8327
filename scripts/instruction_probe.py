"""Does a trained model follow the instruction's turn words? A probe of its first action.

    python scripts/instruction_probe.py --model_path M --data_source D [--split valid_unseen] [--json F]

Reads the episodes whose first action is a turn (RotateLeft / RotateRight) and whose first step sentence names
that direction ("left" / "right"), as the synthetic generator writes "Turn left and go to the ...". The
model's first action is predicted twice, from the same first frame: with the instruction as written, and with
"left" and "right" swapped in every sentence. A model that reads the words turns the other way when they are
swapped; one that ignores them predicts the same. Reports, over those episodes:

- `first_step_accuracy`: the written instruction's prediction equals the expert's first action;
- `follows_swap`: the prediction with swapped words is the other turn, while the written one was right;
- `probability_shift`: mean drop of the expert's turn's probability when the words are swapped (in [-1, 1];
  0 for a model blind to the words);
- `sentence_cosine`: mean cosine similarity of the text tower's pooled features of each first step sentence
  and its swapped version (1 when the frozen text features cannot tell left from right);
- `readout_accuracy`, `readout_follows_swap`: the same two figures for a logistic regression that reads the
  turn from those features alone (standardised per dimension), fitted on the train split's episodes (on
  `--split train`, the episodes it was fitted on). Where the readout follows the swap and the model does
  not, the text features carry the direction and the fusion model has not learned to use it.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

import torch

TURNS = {"RotateLeft_90": "left", "RotateRight_90": "right"}
_DIRECTION = re.compile(r"\b(left|right)\b", flags=re.IGNORECASE)


def swap_directions(sentence: str) -> str:
    """`sentence` with every whole word "left" and "right" exchanged, keeping a capital first letter."""

    def other(match: re.Match[str]) -> str:
        word = match.group(0)
        swapped = "right" if word.lower() == "left" else "left"
        return swapped.capitalize() if word[0].isupper() else swapped

    return _DIRECTION.sub(other, sentence)


def turn_episodes(rows: Any) -> list[dict[str, Any]]:
    """The rows whose first action is a turn that their first step sentence names."""
    out = []
    for row in rows:
        actions, sentences = row["actions"], row["instructions"]
        if not actions or not sentences or actions[0] not in TURNS:
            continue
        words = {w.lower() for w in _DIRECTION.findall(sentences[0])}
        if words == {TURNS[actions[0]]}:
            out.append(row)
    return out


def _first_step_probabilities(model: Any, collator: Any, rows: list[dict[str, Any]]) -> torch.Tensor:
    """(N, num_real_actions) softmax of the first step's action logits, one episode at a time."""
    probs = []
    with torch.no_grad():
        for row in rows:
            logits = model(**collator([row])).action_logits[0, 0, : model.config.num_real_actions]
            probs.append(torch.softmax(logits.float(), dim=-1))
    return torch.stack(probs)


def _first_sentence_features(model: Any, processor: Any, rows: list[dict[str, Any]]) -> torch.Tensor:
    """(2, N, D) pooled text features of each first step sentence: as written, and with the words swapped."""
    sentences = [r["instructions"][0] for r in rows]
    ids = processor.encode_text(sentences + [swap_directions(s) for s in sentences])
    with torch.no_grad():
        return model.get_text_features(ids).float().view(2, len(rows), -1)


def _sentence_cosine(features: torch.Tensor) -> float:
    """Mean cosine of each first step sentence's features and its swapped version's, (2, N, D) -> float."""
    written, swapped = torch.nn.functional.normalize(features, dim=-1)
    return float((written * swapped).sum(dim=-1).mean())


def _is_left(rows: list[dict[str, Any]]) -> torch.Tensor:
    return torch.tensor([TURNS[r["actions"][0]] == "left" for r in rows], dtype=torch.float32)


def text_readout(
    fit_features: torch.Tensor,
    fit_rows: list[dict[str, Any]],
    features: torch.Tensor,
    rows: list[dict[str, Any]],
    steps: int = 500,
) -> dict[str, float]:
    """A logistic regression from the first step sentence's text features to its turn (module docstring).

    Fitted on `fit_rows`' features by full-batch Adam from zero (deterministic), then read on `rows`', written
    and swapped; features as `_first_sentence_features` gives them, (2, N, D).
    """
    fit = fit_features[0]
    mean, std = fit.mean(dim=0), fit.std(dim=0).clamp_min(1e-6)
    x, target = (fit - mean) / std, _is_left(fit_rows)
    weight = torch.zeros(x.shape[1], requires_grad=True)
    bias = torch.zeros(1, requires_grad=True)
    optimizer = torch.optim.Adam([weight, bias], lr=0.05)
    for _ in range(steps):
        optimizer.zero_grad()
        fit_loss = torch.nn.functional.binary_cross_entropy_with_logits(x @ weight + bias, target)
        (fit_loss + 1e-3 * weight.square().sum()).backward()
        optimizer.step()
    with torch.no_grad():
        written, swapped = ((features - mean) / std) @ weight + bias > 0
    right = written == _is_left(rows).bool()
    return {
        "readout_accuracy": float(right.float().mean()),
        "readout_follows_swap": float((right & (swapped != written)).float().mean()),
    }


def probe(model_path: str, data_source: str, split: str) -> dict[str, Any]:
    """The figures of the module docstring for the model on the split (annotation 0 of each trial)."""
    from liam_hf.data.collators import EpisodeCollator
    from liam_hf.data.rows import load_rows
    from liam_hf.loading import load_model

    kind, model, processor, train_cfg = load_model(model_path)
    if kind != "action":
        raise SystemExit(f"--model_path {model_path}: a pre-training model; the probe needs `liam train`'s")
    model.eval()
    rows = turn_episodes(load_rows(data_source, split, annotations="first"))
    if not rows:
        raise SystemExit(f"{data_source} split {split}: no episode starts with a turn its first step names")
    collator = EpisodeCollator(
        processor,
        use_images=model.config.use_images,
        use_map=model.config.use_map,
        map_object_classes=train_cfg.get("map_object_classes", []),
        max_frames=1,
        with_labels=False,
    )
    train = rows if split == "train" else None  # the readout is fitted on the train split's episodes
    fit_rows = train or turn_episodes(load_rows(data_source, "train", annotations="first"))
    if not fit_rows:
        raise SystemExit(f"{data_source} split train: no episode starts with a turn to fit the readout on")
    swapped = [{**r, "instructions": [swap_directions(s) for s in r["instructions"]]} for r in rows]
    features = _first_sentence_features(model, processor, rows)
    fit_features = features if fit_rows is rows else _first_sentence_features(model, processor, fit_rows)
    written_p = _first_step_probabilities(model, collator, rows)
    swapped_p = _first_step_probabilities(model, collator, swapped)
    names = model.config.action_names
    truth = torch.tensor([names.index(r["actions"][0]) for r in rows])
    other = torch.tensor([names.index(_other_turn(r["actions"][0])) for r in rows])
    right = written_p.argmax(-1) == truth
    index = torch.arange(len(rows))
    return {
        "model_path": model_path,
        "split": split,
        "episodes": len(rows),
        "first_step_accuracy": float(right.float().mean()),
        "follows_swap": float((right & (swapped_p.argmax(-1) == other)).float().mean()),
        "probability_shift": float((written_p[index, truth] - swapped_p[index, truth]).mean()),
        "sentence_cosine": _sentence_cosine(features),
        **text_readout(fit_features, fit_rows, features, rows),
    }


def _other_turn(action: str) -> str:
    return next(a for a in TURNS if a != action)


def main(argv: list[str] | None = None) -> int:
    """Run the probe; print its figures (and write them to --json)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model_path", required=True, help="a model folder written by `liam train`")
    parser.add_argument("--data_source", required=True, help="an ALFRED json_2.1.0 folder (synthetic data)")
    parser.add_argument("--split", default="valid_unseen", help="the split to probe")
    parser.add_argument("--json", help="write the figures to this file")
    args = parser.parse_args(argv)
    result = probe(args.model_path, args.data_source, args.split)
    text = json.dumps(result, indent=2) + "\n"
    if args.json:
        Path(args.json).write_text(text, encoding="utf-8")
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
