"""LiamProcessor: open_clip tokenizer parity on real ALFRED text, and the other inputs.

Image / action / object / map processing, padding, errors, and the save / load round trip.
"""

from __future__ import annotations

import glob
import json
import os
import random

import numpy as np
import open_clip
import pytest
import torch
from liam_hf.processing.processing_liam import (
    ACTIONS,
    PAD_ACTION_ID,
    LiamProcessor,
    clean_text,
)
from PIL import Image

#: Where the real ALFRED annotations are looked for:
#: $LIAM_ALFRED_JSON, ../shared beside the repo, /work/shared.
_ALFRED_CANDIDATES = [
    os.environ.get("LIAM_ALFRED_JSON", ""),
    os.path.join(os.path.dirname(__file__), "..", "..", "shared", "alfred", "json_2.1.0"),
    "/work/shared/alfred/json_2.1.0",
]
ALFRED_ROOT = next((p for p in _ALFRED_CANDIDATES if p and os.path.isdir(p)), _ALFRED_CANDIDATES[-1])


@pytest.fixture(scope="module")
def processor() -> LiamProcessor:
    return LiamProcessor.from_open_clip("ViT-B-32")


@pytest.fixture(scope="module")
def oc_tokenizer():
    return open_clip.get_tokenizer("ViT-B-32")


@pytest.fixture(scope="module")
def alfred_annotations() -> list[tuple[str, list[str]]]:
    """(goal, steps) of every annotation of a few hundred real trials, sampled over all splits."""
    files = sorted(glob.glob(os.path.join(ALFRED_ROOT, "*", "*", "*", "traj_data.json")))
    files += sorted(glob.glob(os.path.join(ALFRED_ROOT, "tests_*", "*", "traj_data.json")))
    if not files:
        pytest.skip(f"no ALFRED annotations under {ALFRED_ROOT}")
    files = random.Random(0).sample(files, min(300, len(files)))
    anns = []
    for path in files:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        for ann in data["turk_annotations"]["anns"]:
            anns.append((ann["task_desc"], list(ann["high_descs"])))
    return anns


def _frame(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


# --- tokenizer parity -------------------------------------------------------------------------


def test_sentences_match_open_clip_on_real_alfred(processor, oc_tokenizer, alfred_annotations):
    sentences = [s for goal, steps in alfred_annotations for s in [goal, *steps]]
    assert len(sentences) > 1000
    ours = processor.encode_text(sentences)
    assert ours.dtype == torch.long and ours.shape == (len(sentences), 77)
    assert torch.equal(ours, oc_tokenizer(sentences))


def test_words_and_long_texts_match_open_clip(processor, oc_tokenizer, alfred_annotations):
    words = sorted({w for goal, steps in alfred_annotations for s in [goal, *steps] for w in s.split()})
    assert torch.equal(processor.encode_text(words), oc_tokenizer(words))
    # Whole instructions, many longer than 77 tokens: truncation keeps the end token as open_clip does.
    joined = [" ".join([goal, *steps]) for goal, steps in alfred_annotations]
    ours = processor.encode_text(joined)
    assert (ours[:, -1] == 49407).sum() > 10  # some were truncated
    assert torch.equal(ours, oc_tokenizer(joined))


def test_tricky_text_matches_open_clip(processor, oc_tokenizer):
    texts = [
        "Wow!! Really?!",
        "Put the mug &amp; the cup   on the  table.",
        "caf\u00c3\u00a9 \u201cquoted\u201d don\u2019t",  # mojibake fixed by ftfy
        "Turn LEFT at the 3rd door, then go 12.5 steps",
        "",
        "x " * 200,
        "The <|endoftext|> marker is just text",
    ]
    assert torch.equal(processor.encode_text(texts), oc_tokenizer(texts))


def test_tokenizer_is_a_transformers_clip_tokenizer_with_open_clip_ids(processor, oc_tokenizer):
    from transformers import CLIPTokenizer

    tok = processor.tokenizer
    assert isinstance(tok, CLIPTokenizer)
    text = "Pick up the apple on the counter."
    ids = tok(clean_text(text))["input_ids"]
    expected = oc_tokenizer([text])[0]
    assert ids == expected[: len(ids)].tolist() and expected[len(ids) :].eq(0).all()
    assert (tok.bos_token_id, tok.eos_token_id) == (49406, 49407)


@pytest.mark.parametrize("name", ["RN50", "MobileCLIP2-S0", "MobileCLIP-S1"])
def test_other_backbones_tokenize_as_open_clip(name, alfred_annotations):
    sentences = [s for goal, steps in alfred_annotations[:40] for s in [goal, *steps]]
    proc = LiamProcessor.from_open_clip(name)
    assert torch.equal(proc.encode_text(sentences), open_clip.get_tokenizer(name)(sentences))


def test_tokenizer_truncation_keeps_the_end_token(processor, oc_tokenizer):
    text = "walk to the counter and " * 30
    ids = processor.tokenizer(clean_text(text), truncation=True)["input_ids"]
    assert len(ids) == 77 and ids == oc_tokenizer([text])[0].tolist() and ids[-1] == 49407


# --- language granularity ---------------------------------------------------------------------


def test_word_granularity_one_row_per_word(oc_tokenizer):
    proc = LiamProcessor.from_open_clip("ViT-B-32", language_granularity="word")
    instruction = ["Put a washed apple in the fridge.", "Turn left, go to the sink."]
    out = proc(instructions=[instruction])
    words = ["put", "a", "washed", "apple", "in", "the", "fridge", "turn", "left", "go", "to", "the", "sink"]
    assert proc.split_instruction(instruction) == words
    assert out["input_ids"].shape == (1, len(words), 77)
    assert torch.equal(out["input_ids"][0], oc_tokenizer(words))


def test_sentence_granularity_one_row_per_sentence(oc_tokenizer):
    proc = LiamProcessor.from_open_clip("ViT-B-32", language_granularity="sentence")
    goal, steps = "Put a washed apple in the fridge.", ["Turn left. Go to the sink.", "Wash the apple."]
    out = proc(instructions=[[goal, *steps], "Go left. Then stop!"])
    assert out["input_ids"].shape == (2, 3, 77)
    assert torch.equal(out["input_ids"][0], oc_tokenizer([goal, *steps]))
    # A plain string is split into its sentences; the shorter episode gets an all-zero padding row.
    assert torch.equal(out["input_ids"][1, :2], oc_tokenizer(["Go left.", "Then stop!"]))
    assert out["input_ids"][1, 2].eq(0).all()
    assert out["text_attention_mask"].tolist() == [[1, 1, 1], [1, 1, 0]]


def test_token_granularity_chunks_the_joined_instruction(alfred_annotations):
    proc = LiamProcessor.from_open_clip("ViT-B-32", language_granularity="token")
    goal, steps = max(alfred_annotations, key=lambda a: len(" ".join([a[0], *a[1]])))
    body = open_clip.tokenizer.SimpleTokenizer().encode(" ".join([goal, *steps]))
    assert len(body) > 75
    rows = proc.tokenize_instruction([goal, *steps])
    assert rows.shape == (-(-len(body) // 75), 77)
    got = []
    for row in rows.tolist():
        assert row[0] == 49406
        end = row.index(49407)
        assert all(t == 0 for t in row[end + 1 :])
        got += row[1:end]
    assert got == body  # every BPE token once, in order
    short = proc.tokenize_instruction("Go left.")
    assert torch.equal(short, open_clip.get_tokenizer("ViT-B-32")(["Go left."]))


def test_granularity_is_saved_with_the_processor(tmp_path):
    proc = LiamProcessor.from_open_clip("ViT-B-32", language_granularity="sentence")
    proc.save_pretrained(tmp_path)
    assert LiamProcessor.from_pretrained(tmp_path).language_granularity == "sentence"
    with pytest.raises(ValueError, match="language_granularity must be one of"):
        LiamProcessor.from_open_clip("ViT-B-32", language_granularity="paragraph")


# --- images -----------------------------------------------------------------------------------


def _reference_preprocess(frame: np.ndarray, size: int, mean, std, resample) -> np.ndarray:
    """CLIP preprocessing written out by hand: shortest side to `size`, centre crop, scale, normalise."""
    img = Image.fromarray(frame)
    w, h = img.size
    if w <= h:
        new_w, new_h = size, int(size * h / w)
    else:
        new_w, new_h = int(size * w / h), size
    img = img.resize((new_w, new_h), resample)
    top, left = round((new_h - size) / 2.0), round((new_w - size) / 2.0)
    img = img.crop((left, top, left + size, top + size))
    x = np.asarray(img, dtype=np.float32).transpose(2, 0, 1) / 255.0
    return (x - np.asarray(mean, np.float32)[:, None, None]) / np.asarray(std, np.float32)[:, None, None]


@pytest.mark.parametrize(
    "name,pretrained,size,resample",
    [("ViT-B-32", None, 224, Image.BICUBIC), ("RN50", None, 224, Image.BICUBIC),
     ("MobileCLIP-S1", "datacompdr", 256, Image.BILINEAR)],
)  # fmt: skip
def test_images_are_clip_preprocessed(name, pretrained, size, resample):
    proc = LiamProcessor.from_open_clip(name, pretrained=pretrained)
    frames = [_frame(300, 300, 0), _frame(300, 400, 1), _frame(420, 300, 2)]
    pixels = proc.preprocess_images([frames[0], Image.fromarray(frames[1]), frames[2]])
    assert pixels.shape == (3, 3, size, size) and pixels.dtype == torch.float32
    for frame, got in zip(frames, pixels, strict=True):
        ref = _reference_preprocess(frame, size, proc.image_mean, proc.image_std, resample)
        np.testing.assert_allclose(got.numpy(), ref, atol=1e-5)
    if pretrained:  # MobileCLIP's tag uses no normalisation
        assert proc.image_mean == [0.0, 0.0, 0.0] and proc.image_std == [1.0, 1.0, 1.0]


def test_images_equal_open_clip_preprocess_exactly(processor):
    """The batched fast path gives exactly what open_clip's own transform gives frame by frame."""
    reference = open_clip.image_transform(224, is_train=False)
    frames = [Image.fromarray(_frame(300, 300, 5)), Image.fromarray(_frame(240, 320, 6)).convert("L")]
    expected = torch.stack([reference(f) for f in frames])
    assert torch.equal(processor.preprocess_images(frames), expected)


def test_resized_uint8_frames_normalise_to_the_pixel_values(processor):
    """`preprocess_images` is `normalize_images(resize_images(...))`: what the pixel cache relies on."""
    frames = [Image.fromarray(_frame(300, 300, 7)), _frame(240, 320, 8)]
    resized = processor.resize_images(frames)
    assert resized.dtype == torch.uint8 and resized.shape == (2, 3, 224, 224)
    assert torch.equal(processor.normalize_images(resized), processor.preprocess_images(frames))
    assert processor.resize_images([]).shape == (0, 3, 224, 224)
    with pytest.raises(TypeError, match=r"resize_images' \(N, 3, S, S\) uint8 tensor, got Tensor of shape"):
        processor.normalize_images(resized.float())


def test_image_settings_follow_the_open_clip_config():
    cfg = open_clip.get_model_config("ViT-B-32")
    cfg["vision_cfg"]["image_size"] = 64
    cfg["preprocess_cfg"] = {"mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25]}
    proc = LiamProcessor.from_open_clip("ViT-B-32", clip_model_config=cfg)
    assert (proc.image_size, proc.image_mean, proc.image_std) == (64, [0.5] * 3, [0.25] * 3)
    assert proc.preprocess_images([_frame(300, 300, 0)]).shape == (1, 3, 64, 64)


def test_bad_frames_are_rejected_with_the_place(processor):
    with pytest.raises(ValueError, match=r"frames\[1\]\[0\]: expected a PIL image or an HxWx3 uint8 array"):
        processor(frames=[[_frame(300, 300, 0)], [np.zeros((3, 300, 300), np.float32)]])
    with pytest.raises(TypeError, match=r"frames\[0\] must be the list of frames of episode 0"):
        processor(frames=[_frame(300, 300, 0)])
    with pytest.raises(ValueError, match="the batch is empty"):
        processor(instructions=[])


def test_an_episode_may_be_a_stack_of_frames(processor):
    stack = np.stack([_frame(300, 300, i) for i in range(3)])
    a = processor(frames=[stack])["pixel_values"]
    b = processor(frames=[list(stack)])["pixel_values"]
    assert a.shape == (1, 3, 3, 224, 224) and torch.equal(a, b)


# --- actions, objects, maps -------------------------------------------------------------------


def test_actions_by_api_or_discrete_name_and_objects():
    proc = LiamProcessor.from_open_clip("ViT-B-32")
    out = proc(
        actions=[["MoveAhead", "RotateLeft_90", "PickupObject", "<<stop>>"], ["LookDown", "<<stop>>"]],
        objects=[[None, "NoObject", "Apple|-1.2|0.9|1.0|AppleSliced_1", None], [None, None]],
    )
    assert out["action_ids"].tolist() == [[4, 2, 5, 12], [0, 12, PAD_ACTION_ID, PAD_ACTION_ID]]
    assert out["labels"].tolist() == [[4, 2, 5, 12], [0, 12, -100, -100]]
    assert out["object_labels"].tolist() == [[0, 0, 2, 0], [0, 0, -100, -100]]
    assert out["step_mask"].tolist() == [[1, 1, 1, 1], [1, 1, 0, 0]]
    assert out["lengths"].tolist() == [4, 2]
    assert proc.decode_actions(out["action_ids"][1]) == ["LookDown_15", "<<stop>>", "<<pad>>", "<<pad>>"]
    assert ACTIONS[12] == "<<stop>>"


def test_unknown_action_or_object_names_the_episode_and_step(processor):
    with pytest.raises(ValueError, match=r"unknown action 'Jump' in actions\[1\], step 2"):
        processor(actions=[["MoveAhead"], ["MoveAhead", "LookUp", "Jump"]])
    with pytest.raises(ValueError, match=r"unknown object class 'Banana' in objects\[0\], step 1"):
        processor(actions=[["PickupObject", "PutObject"]], objects=[[None, "Banana"]])
    with pytest.raises(ValueError, match=r"'<<pad>>' is padding"):
        processor(actions=[["<<pad>>"]])


def test_maps_are_average_pooled_to_60():
    proc = LiamProcessor.from_open_clip("ViT-B-32", map_channels=4)
    raw = np.random.default_rng(0).random((3, 4, 240, 240)).astype(np.float32)
    out = proc(maps=[raw, raw[:2]])
    assert out["maps"].shape == (2, 3, 4, 60, 60) and out["maps"].dtype == torch.float32
    expected = torch.nn.functional.avg_pool2d(torch.from_numpy(raw), 4)
    torch.testing.assert_close(out["maps"][0], expected)
    assert out["maps"][1, 2].eq(0).all()  # padding is zeros, never a copy of a real map
    assert out["lengths"].tolist() == [3, 2]
    small = np.random.default_rng(1).random((2, 4, 60, 60)).astype(np.float32)
    assert torch.equal(proc.preprocess_maps(small), torch.from_numpy(small))


def test_bad_maps_get_clear_errors():
    proc = LiamProcessor.from_open_clip("ViT-B-32", map_channels=4)
    with pytest.raises(
        ValueError, match=r"maps\[0\]: expected an array of shape \(T, C, H, W\), got shape \(4, 240, 240\)"
    ):
        proc(maps=[np.zeros((4, 240, 240))])
    with pytest.raises(ValueError, match=r"maps\[0\]: expected 4 map channels .* channels-last"):
        proc(maps=[np.zeros((2, 240, 240, 4))])
    with pytest.raises(ValueError, match=r"multiples of 60 .* got 100x100"):
        proc(maps=[np.zeros((2, 4, 100, 100))])
    with pytest.raises(ValueError, match=r"same number of channels"):
        LiamProcessor.from_open_clip("ViT-B-32")(maps=[np.zeros((1, 4, 60, 60)), np.zeros((1, 5, 60, 60))])


# --- the batch --------------------------------------------------------------------------------


def test_full_episode_batch_shapes_and_padding(processor):
    frames = [[_frame(300, 300, i) for i in range(3)], [_frame(300, 300, 9)]]
    out = processor(
        instructions=[["Get the apple.", "Walk left.", "Pick it up."], "Stop."],
        frames=frames,
        actions=[["MoveAhead", "PickupObject", "<<stop>>"], ["<<stop>>"]],
        objects=[[None, "Apple", None], [None]],
        maps=[np.ones((3, 4, 240, 240)), np.ones((1, 4, 240, 240))],
    )
    assert set(out) == {"input_ids", "text_attention_mask", "pixel_values", "action_ids", "labels",
                        "object_labels", "maps", "step_mask", "lengths"}  # fmt: skip
    assert out["pixel_values"].shape == (2, 3, 3, 224, 224)
    assert torch.equal(out["pixel_values"][1, 0], processor.preprocess_images(frames[1])[0])
    assert out["pixel_values"][1, 1:].eq(0).all()
    assert out["maps"].shape == (2, 3, 4, 60, 60)
    assert out["lengths"].tolist() == [3, 1]
    # Without frames there are no pixel_values; T comes from actions or maps.
    out = processor(instructions=["Stop."], frames=[[]], actions=[["MoveAhead", "<<stop>>"]])
    assert "pixel_values" not in out and out["action_ids"].shape == (1, 2)
    np_out = processor(actions=[["<<stop>>"]], return_tensors="np")
    assert isinstance(np_out["action_ids"], np.ndarray)


def test_mismatched_lengths_name_the_episode_and_lengths(processor):
    with pytest.raises(ValueError, match=r"episode 1: .*frames has 2, actions has 3"):
        processor(
            frames=[[_frame(300, 300, 0)], [_frame(300, 300, 0)] * 2],
            actions=[["<<stop>>"], ["MoveAhead", "MoveAhead", "<<stop>>"]],
        )
    with pytest.raises(ValueError, match=r"episode 0: .*actions has 2.*maps has 3"):
        processor(actions=[["MoveAhead", "<<stop>>"]], maps=[np.zeros((3, 4, 60, 60))])
    with pytest.raises(ValueError, match=r"actions has 1 episodes but the batch has 2"):
        processor(instructions=["a", "b"], actions=[["<<stop>>"]])
    with pytest.raises(TypeError, match=r"instructions must be a list with one entry per episode"):
        processor(instructions="Go left.")
    with pytest.raises(ValueError, match=r"instructions\[1\] is empty"):
        processor(instructions=["Go.", ["  ", ""]])


# --- save / load ------------------------------------------------------------------------------


def test_save_and_load_give_the_same_outputs(tmp_path):
    proc = LiamProcessor.from_open_clip(
        "MobileCLIP-S1", pretrained="datacompdr", language_granularity="sentence", map_channels=4
    )
    proc.save_pretrained(tmp_path)
    loaded = LiamProcessor.from_pretrained(tmp_path)
    kwargs = {
        "instructions": [["Put the mug in the sink.", "Walk ahead!! Then turn left."], "Go."],
        "frames": [[_frame(300, 300, 1), _frame(300, 300, 2)], [_frame(300, 300, 3)]],
        "actions": [["MoveAhead", "<<stop>>"], ["<<stop>>"]],
        "objects": [[None, None], [None]],
        "maps": [np.random.default_rng(0).random((2, 4, 240, 240)), np.zeros((1, 4, 240, 240))],
    }
    a, b = proc(**kwargs), loaded(**kwargs)
    assert set(a) == set(b)
    for key in a:
        assert torch.equal(a[key], b[key]), key
    for attr in (
        "language_granularity",
        "image_size",
        "image_mean",
        "image_std",
        "interpolation",
        "map_channels",
    ):
        assert getattr(loaded, attr) == getattr(proc, attr), attr


def test_unsupported_tokenizer_is_refused():
    with pytest.raises(ValueError, match="reproduces only open_clip's CLIP BPE tokenizer"):
        LiamProcessor.from_open_clip("ViT-B-16-SigLIP")
    with pytest.raises(ValueError, match="unknown open_clip model name 'No-Such-Model'"):
        LiamProcessor.from_open_clip("No-Such-Model")
