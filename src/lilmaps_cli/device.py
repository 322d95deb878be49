"""Which torch device a run uses: the one place ``--device auto|cpu|cuda[:N]`` is resolved
(mapping, map loading and the maskclip encoder), and the one place ``--precision auto``
is resolved (bf16 where the hardware runs it fast, fp32 elsewhere)."""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import DependencyError, LilmapsError

if TYPE_CHECKING:
    import torch


def resolve_device(device: str) -> torch.device:
    """``auto`` (or empty) -> cuda if available else cpu; ``cuda`` without a GPU is an
    error; anything torch does not know is a usage error."""
    import torch

    if device in ("", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise DependencyError("--device cuda requested but torch sees no CUDA device")
    try:
        return torch.device(device)
    except RuntimeError as e:
        raise LilmapsError(f"unknown device {device!r} (auto, cpu, cuda)") from e


PRECISIONS = ("auto", "fp32", "bf16")
#: /proc/cpuinfo flags of CPUs with native bfloat16 matrix products
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


#: /proc/cpuinfo flags that decide how fast and in what precision the products run (a
#: manifest names them: results of bf16 and fp32 runs differ in the last digits)
SIMD_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16")


def _cpuinfo_fields(cpuinfo: str | Path) -> dict[str, str]:
    """The first processor's ``key: value`` lines of ``cpuinfo`` (empty where unreadable)."""
    try:
        text = Path(cpuinfo).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return {}
    fields: dict[str, str] = {}
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        if sep:
            fields.setdefault(name.strip(), value.strip())
    return fields


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags (Linux ``/proc/cpuinfo``; empty where it is not readable)."""
    return set(_cpuinfo_fields(cpuinfo).get("flags", "").split())


def cpu_description(cpuinfo: str | Path = "/proc/cpuinfo") -> dict[str, object]:
    """What a run's numbers depend on in the CPU: its model name (``platform.processor()``
    where ``/proc/cpuinfo`` has none) and family / model numbers (a virtual machine may
    name only the vendor's line: "AMD EPYC" is Zen 3 at 25/1, Zen 5 at 26/...), which of
    :data:`SIMD_FLAGS` it has, and the precision ``--precision auto`` resolves to on it."""
    import platform

    fields = _cpuinfo_fields(cpuinfo)
    flags = set(fields.get("flags", "").split())
    fast_bf16 = bool(flags & set(BF16_CPU_FLAGS)) if flags else cpu_has_fast_bf16()
    family, model = fields.get("cpu family"), fields.get("model")
    return {"model": fields.get("model name") or platform.processor(),
            "family_model": f"{family}/{model}" if family and model else "",
            "simd": [f for f in SIMD_FLAGS if f in flags],
            "precision_auto": "bf16" if fast_bf16 else "fp32"}


@cache
def cpu_has_fast_bf16() -> bool:
    """True where the CPU has AMX-BF16 or AVX512-BF16 (``/proc/cpuinfo``; elsewhere torch's
    own check, which is private API and so only a fallback)."""
    if cpu_flags() & set(BF16_CPU_FLAGS):
        return True
    try:
        import torch

        return bool(torch.cpu._is_avx512_bf16_supported())  # type: ignore[attr-defined]
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` -> ``bf16`` on a CPU with native bf16 products or a CUDA device that supports
    bf16, ``fp32`` elsewhere; ``fp32`` and ``bf16`` are kept as given."""
    if precision not in PRECISIONS:
        raise LilmapsError(f"precision must be one of {', '.join(PRECISIONS)}, got "
                           f"{precision!r}")
    if precision != "auto":
        return precision
    if device.type == "cpu":
        return "bf16" if cpu_has_fast_bf16() else "fp32"
    if device.type == "cuda":
        import torch

        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "fp32"
