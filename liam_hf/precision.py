"""Mixed precision: the one rule for what `mixed_precision: auto` means, and the autocast context for it.

bf16 autocast pays only where the hardware computes in bf16 natively: a CUDA GPU with bf16 support, or a
CPU with AMX (amx_bf16) or AVX512_BF16. On any other CPU bf16 matmuls are emulated: about 4x slower than
fp32 with AVX-512 (measured: 33 vs 122 GFLOP/s on a Xeon without either extension), over 500x with AVX2 only
(0.30 vs 166 GFLOP/s on an AMD EPYC without AVX-512), so `auto` picks fp32 there. Even on a native-bf16
CPU a small model's matmuls are too small to gain from bf16 and pay for the per-shape kernels (measured:
`liam demo`, widest layer 128, took 186 s in bf16 and 138 s in fp32 on an AMD EPYC with AVX512_BF16), so on
a CPU `auto` also asks for a model at least `CPU_BF16_MIN_WIDTH` wide. The hardware is checked once per
process and the choice is logged.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

#: The values a `mixed_precision` field accepts ("no" is fp32).
PRECISIONS = ("auto", "no", "bf16", "fp16")

#: /proc/cpuinfo flags that mean the CPU runs bf16 matmuls natively.
NATIVE_BF16_CPU_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})

#: The narrowest model (widest layer, `model_width`) that `auto` runs in bf16 on a CPU. Measured on an AMD
#: EPYC with AVX512_BF16 (`python -m benchmarks.precision_width`, batches of varying episode length as in
#: training): the demo's model (128 wide) steps 0.79x as fast in bf16 as in fp32, ViT-B-32-config models
#: (768) 1.26x to 2.47x faster.
CPU_BF16_MIN_WIDTH = 256


def model_width(config: Any) -> int:
    """The widest layer of a LIAM model: its hidden size or its CLIP towers' widths, whichever is larger.

    `config` is a LiamConfig or its dict (config.json, or the `model` overrides of a training config).
    """
    values = config if isinstance(config, Mapping) else config.to_dict()
    clip = values.get("clip_model_config") or {}
    towers = [(clip.get(k) or {}).get("width") for k in ("vision_cfg", "text_cfg")]
    widths = [values.get("hidden_size"), *towers]
    return max(int(w) for w in widths if w is not None)


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> frozenset[str] | None:
    """The CPU's feature flags from the first `flags` line of /proc/cpuinfo; None where it cannot be read."""
    try:
        text = Path(cpuinfo).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return None


def native_bf16(
    device_type: str, *, flags: Iterable[str] | None = None, cuda_bf16: bool | None = None
) -> tuple[bool, str]:
    """(whether bf16 is native on this device, why).

    ``flags`` / ``cuda_bf16`` are for tests; by default the CPU flags come from /proc/cpuinfo and CUDA's
    answer from torch.
    """
    if device_type == "cuda":
        if cuda_bf16 is None:
            import torch

            cuda_bf16 = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        return cuda_bf16, "CUDA device with bf16" if cuda_bf16 else "CUDA device without bf16"
    if device_type != "cpu":
        return False, f"no native-bf16 rule for device {device_type!r}"
    found = cpu_flags() if flags is None else frozenset(flags)
    if found is None:
        return False, "CPU flags unknown (no /proc/cpuinfo)"
    native = sorted(found & NATIVE_BF16_CPU_FLAGS)
    if native:
        return True, f"CPU has {', '.join(native)}"
    return (
        False,
        "CPU has neither AMX (amx_bf16) nor AVX512_BF16: bf16 would be emulated, 4x (AVX-512) to 500x (AVX2) "
        "slower than fp32",
    )


def decide_precision(
    requested: str,
    device_type: str,
    *,
    width: int | None = None,
    flags: Iterable[str] | None = None,
    cuda_bf16: bool | None = None,
) -> tuple[str, str]:
    """(the precision to use: "no" | "bf16" | "fp16", why). Anything but "auto" is kept as asked.

    `width` is the model's `model_width`; None (not known) leaves the size out of the decision.
    """
    if requested not in PRECISIONS:
        raise ValueError(f"mixed_precision must be one of {', '.join(PRECISIONS)}, got {requested!r}")
    if requested != "auto":
        return requested, "as configured"
    native, why = native_bf16(device_type, flags=flags, cuda_bf16=cuda_bf16)
    if native and device_type == "cpu" and width is not None and width < CPU_BF16_MIN_WIDTH:
        return "no", (
            f"auto: {why}, but the model's widest layer is {width} (< {CPU_BF16_MIN_WIDTH}): too small for "
            "bf16 to pay on a CPU"
        )
    return ("bf16" if native else "no"), f"auto: {why}"


def default_device_type() -> str:
    """The device type training and evaluation run on: "cuda" where a GPU is visible, else "cpu"."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


@functools.cache
def _resolve_once(requested: str, device_type: str, width: int | None) -> str:
    choice, why = decide_precision(requested, device_type, width=width)
    if requested == "auto":
        label = "fp32" if choice == "no" else choice
        logger.warning("mixed_precision auto -> %s on %s (%s)", label, device_type, why)
    return choice


def resolve_precision(requested: str, device_type: str | None = None, *, width: int | None = None) -> str:
    """The precision to run with on this machine ("no" | "bf16" | "fp16") for a model `width` wide.

    "auto" is decided once per process, device and width, and logged.
    """
    if requested not in PRECISIONS:
        raise ValueError(f"mixed_precision must be one of {', '.join(PRECISIONS)}, got {requested!r}")
    return _resolve_once(requested, device_type or default_device_type(), width)


def autocast(precision: str, device_type: str | None = None, *, width: int | None = None) -> Any:
    """The autocast context for a `mixed_precision` value ("auto" resolved first); fp32 is a no-op."""
    import torch

    device_type = device_type or default_device_type()
    choice = resolve_precision(precision, device_type, width=width)
    if choice == "no":
        return contextlib.nullcontext()
    return torch.autocast(device_type, dtype=torch.bfloat16 if choice == "bf16" else torch.float16)
