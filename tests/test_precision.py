"""`mixed_precision: auto`: bf16 only where the hardware runs it natively, fp32 otherwise."""

from __future__ import annotations

import json
import logging

import pytest
import torch

from liam_hf import precision
from liam_hf.precision import autocast, cpu_flags, decide_precision, resolve_precision

XEON_NO_BF16 = ["fpu", "sse2", "avx2", "avx512f", "avx512dq", "avx512cd", "avx512bw", "avx512vl"]
SAPPHIRE_RAPIDS = XEON_NO_BF16 + ["avx512_bf16", "amx_bf16", "amx_tile", "amx_int8"]


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (XEON_NO_BF16, "no"),
        (SAPPHIRE_RAPIDS, "bf16"),
        (XEON_NO_BF16 + ["avx512_bf16"], "bf16"),
        (XEON_NO_BF16 + ["amx_bf16"], "bf16"),
        (["amx_tile"], "no"),  # AMX tiles without the bf16 unit
        ([], "no"),
    ],
)
def test_auto_on_cpu_follows_the_native_bf16_flags(flags: list[str], expected: str) -> None:
    choice, why = decide_precision("auto", "cpu", flags=flags)
    assert choice == expected
    assert why.startswith("auto: ")


@pytest.mark.parametrize(("cuda_bf16", "expected"), [(True, "bf16"), (False, "no")])
def test_auto_on_cuda_follows_bf16_support(cuda_bf16: bool, expected: str) -> None:
    assert decide_precision("auto", "cuda", cuda_bf16=cuda_bf16)[0] == expected


def test_auto_on_an_unknown_device_is_fp32() -> None:
    assert decide_precision("auto", "mps")[0] == "no"


@pytest.mark.parametrize("value", ["no", "bf16", "fp16"])
def test_explicit_values_are_kept_whatever_the_hardware(value: str) -> None:
    assert decide_precision(value, "cpu", flags=XEON_NO_BF16)[0] == value
    assert decide_precision(value, "cpu", flags=SAPPHIRE_RAPIDS)[0] == value


def test_bad_value_names_the_field_and_the_choices() -> None:
    with pytest.raises(ValueError, match="mixed_precision must be one of auto, no, bf16, fp16, got 'fp8'"):
        decide_precision("fp8", "cpu", flags=[])
    with pytest.raises(ValueError, match="mixed_precision"):
        resolve_precision("bfloat16", "cpu")


def test_cpu_flags_reads_the_flags_line(tmp_path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Xeon\nflags\t\t: fpu avx512f amx_bf16\n\nprocessor\t: 1\n")
    assert cpu_flags(info) == frozenset({"fpu", "avx512f", "amx_bf16"})
    assert cpu_flags(tmp_path / "missing") is None
    (tmp_path / "empty").write_text("processor : 0\n")
    assert cpu_flags(tmp_path / "empty") is None


def test_unknown_cpu_flags_mean_fp32(monkeypatch) -> None:
    monkeypatch.setattr(precision, "cpu_flags", lambda: None)
    choice, why = decide_precision("auto", "cpu")
    assert choice == "no" and "unknown" in why


def test_auto_is_decided_once_and_logged(monkeypatch, caplog) -> None:
    calls = []

    def fake_flags() -> frozenset[str]:
        calls.append(1)
        return frozenset(SAPPHIRE_RAPIDS)

    monkeypatch.setattr(precision, "cpu_flags", fake_flags)
    precision._resolve_once.cache_clear()
    try:
        with caplog.at_level(logging.INFO, logger="liam_hf.precision"):
            assert resolve_precision("auto", "cpu") == "bf16"
            assert resolve_precision("auto", "cpu") == "bf16"
        assert len(calls) == 1
        assert "mixed_precision auto -> bf16 on cpu" in caplog.text and "amx_bf16" in caplog.text
    finally:
        precision._resolve_once.cache_clear()


def test_autocast_runs_fp32_or_bf16_as_resolved(monkeypatch) -> None:
    x = torch.randn(4, 4)
    with autocast("no", "cpu"):
        assert (x @ x).dtype == torch.float32
    with autocast("bf16", "cpu"):
        assert (x @ x).dtype == torch.bfloat16
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset(XEON_NO_BF16))
    precision._resolve_once.cache_clear()
    try:
        with autocast("auto", "cpu"):
            assert (x @ x).dtype == torch.float32
    finally:
        precision._resolve_once.cache_clear()


def test_auto_is_the_default_of_every_config_and_config_file() -> None:
    from pathlib import Path

    import yaml

    from liam_hf.commands.configs import DemoConfig
    from liam_hf.evaluation.config import EvalConfig
    from liam_hf.training.config import TrainConfig

    assert (
        TrainConfig().mixed_precision
        == EvalConfig().mixed_precision
        == DemoConfig().mixed_precision
        == "auto"
    )
    configs = Path(__file__).resolve().parents[1] / "configs"
    for path in sorted(configs.glob("*.yaml")):
        value = (yaml.safe_load(path.read_text()) or {}).get("mixed_precision", "auto")
        assert value == "auto", f"{path.name} sets mixed_precision: {value}"


def test_the_trainer_runs_the_resolved_precision(monkeypatch, tmp_path) -> None:
    from liam_hf.training.config import TrainConfig
    from liam_hf.training.trainer import make_accelerator

    precision._resolve_once.cache_clear()
    try:
        for flags, expected in ((XEON_NO_BF16, "no"), (SAPPHIRE_RAPIDS, "bf16")):
            monkeypatch.setattr(precision, "cpu_flags", lambda flags=flags: frozenset(flags))
            precision._resolve_once.cache_clear()
            cfg = TrainConfig(output_dir=str(tmp_path), log_with="none")
            assert make_accelerator(cfg).mixed_precision == expected
    finally:
        precision._resolve_once.cache_clear()


#: /proc/cpuinfo flags of the AMD EPYC (family 26) that measured CPU_BF16_MIN_WIDTH: AVX512_BF16, no AMX.
EPYC_BF16 = XEON_NO_BF16 + ["avx512_bf16", "avx512_vnni"]


@pytest.mark.parametrize(("width", "expected"), [(64, "no"), (128, "no"), (255, "no"), (256, "bf16"),
                                                 (768, "bf16"), (None, "bf16")])  # fmt: skip
def test_auto_on_a_native_bf16_cpu_runs_small_models_in_fp32(width: int | None, expected: str) -> None:
    choice, why = decide_precision("auto", "cpu", width=width, flags=EPYC_BF16)
    assert choice == expected
    if expected == "no":
        assert f"widest layer is {width} (< {precision.CPU_BF16_MIN_WIDTH})" in why


def test_the_width_rule_is_for_cpus_with_native_bf16_only() -> None:
    assert decide_precision("auto", "cpu", width=768, flags=XEON_NO_BF16)[0] == "no"
    assert decide_precision("auto", "cuda", width=64, cuda_bf16=True)[0] == "bf16"
    assert decide_precision("bf16", "cpu", width=64, flags=EPYC_BF16)[0] == "bf16"


def test_model_width_is_the_widest_of_the_fusion_model_and_the_clip_towers() -> None:
    from liam_hf.modeling.configuration_liam import LiamConfig

    from liam_hf.commands.demo import DEMO_MODEL

    assert precision.model_width(DEMO_MODEL) == 128
    assert precision.model_width(LiamConfig()) == 768  # ViT-B-32: hidden 768, towers 768 / 512
    small_clip = DEMO_MODEL["clip_model_config"]  # vision width 128, text width 64
    assert precision.model_width(LiamConfig(hidden_size=128, clip_model_config=small_clip)) == 128
    assert precision.model_width({"hidden_size": 64, "clip_model_config": small_clip}) == 128


def test_the_trainer_decides_for_the_model_it_will_build(monkeypatch, tmp_path) -> None:
    from liam_hf.commands.demo import DEMO_MODEL
    from liam_hf.training.config import TrainConfig
    from liam_hf.training.trainer import make_accelerator, planned_model_width

    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset(EPYC_BF16))
    precision._resolve_once.cache_clear()
    try:
        demo = TrainConfig(output_dir=str(tmp_path), log_with="none", model=dict(DEMO_MODEL))
        paper = TrainConfig(output_dir=str(tmp_path), log_with="none")
        assert (planned_model_width(demo), planned_model_width(paper)) == (128, 768)
        assert make_accelerator(demo).mixed_precision == "no"
        assert make_accelerator(paper).mixed_precision == "bf16"
        folder = tmp_path / "init"
        folder.mkdir()
        saved = {"model_type": "liam", "hidden_size": 128}
        saved["clip_model_config"] = DEMO_MODEL["clip_model_config"]
        (folder / "config.json").write_text(json.dumps(saved))
        assert planned_model_width(TrainConfig(output_dir=str(tmp_path), init_from=str(folder))) == 128
    finally:
        precision._resolve_once.cache_clear()


def test_the_demo_runs_its_matching_accuracies_in_its_own_precision(monkeypatch, tmp_path) -> None:
    """`liam demo --mixed_precision no` measured zero-shot / pre-trained matching under `auto` before."""
    import types

    from liam_hf.modeling.modeling_liam import LiamForContrastivePretraining

    import liam_hf.data.rows as rows
    import liam_hf.evaluation.evaluate as evaluate
    import liam_hf.training.trainer as trainer
    from liam_hf.commands import demo
    from liam_hf.commands.configs import DemoConfig

    asked = []
    fake_model = types.SimpleNamespace(config=types.SimpleNamespace(pretraining_stage=None))
    monkeypatch.setattr(rows, "load_rows", lambda *a, **k: [])
    monkeypatch.setattr(trainer, "build_model", lambda cfg: (fake_model, None))
    monkeypatch.setattr(trainer, "train", lambda cfg: tmp_path / cfg.stage)
    monkeypatch.setattr(LiamForContrastivePretraining, "from_pretrained", lambda path: fake_model)

    def matching(*args: object, mixed_precision: str = "auto") -> dict:
        asked.append(mixed_precision)
        return {}

    monkeypatch.setattr(evaluate, "matching_accuracies", matching)
    cfg = DemoConfig(out=str(tmp_path), mixed_precision="no")
    demo._pretrain(cfg, tmp_path, tmp_path / "data", lambda name, start: None)
    assert asked == ["no", "no", "no"]
