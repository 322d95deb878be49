"""``--precision auto``: bf16 where the CPU has AMX-BF16 or AVX512-BF16, fp32 elsewhere."""

from __future__ import annotations

import pytest
import torch

from lilmaps_cli import device
from lilmaps_cli.errors import LilmapsError

CPUINFO = """processor\t: 0
flags\t\t: fpu sse2 avx2 avx512f {extra}
bogomips\t: 4000
"""


@pytest.mark.parametrize(("extra", "fast"), [("amx_bf16 amx_tile", True),
                                             ("avx512_bf16", True), ("avx512vnni", False)])
def test_cpu_flags_name_the_bf16_units(tmp_path, extra, fast):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO.format(extra=extra))
    flags = device.cpu_flags(path)
    assert {"avx2", "avx512f"} <= flags
    assert bool(flags & set(device.BF16_CPU_FLAGS)) is fast


def test_unreadable_cpuinfo_gives_no_flags(tmp_path):
    assert device.cpu_flags(tmp_path / "missing") == set()


@pytest.mark.parametrize(("fast", "want"), [(True, "bf16"), (False, "fp32")])
def test_auto_precision_follows_the_cpu(monkeypatch, fast, want):
    monkeypatch.setattr(device, "cpu_has_fast_bf16", lambda: fast)
    cpu = torch.device("cpu")
    assert device.resolve_precision("auto", cpu) == want
    assert device.resolve_precision("fp32", cpu) == "fp32"  # explicit choices are kept
    assert device.resolve_precision("bf16", cpu) == "bf16"


def test_unknown_precision_is_a_usage_error():
    with pytest.raises(LilmapsError, match="precision must be one of auto, fp32, bf16"):
        device.resolve_precision("fp16", torch.device("cpu"))


def test_the_cpu_description_names_model_family_and_simd(tmp_path):
    """The manifest's ``host.cpu``: a VM that calls both a Zen 3 and a Zen 5 "AMD EPYC"
    is told apart by family / model, and the flags say what ``auto`` runs."""
    path = tmp_path / "cpuinfo"
    path.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\n"
                    "model\t\t: 1\nmodel name\t: AMD EPYC\n"
                    "flags\t\t: fpu sse2 fma avx2 sha_ni\n")
    assert device.cpu_description(path) == {"model": "AMD EPYC", "family_model": "25/1",
                                             "simd": ["avx2", "fma"],
                                             "precision_auto": "fp32"}
    path.write_text("cpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n"
                    "flags\t\t: avx2 fma avx512f avx512_bf16\n")
    d = device.cpu_description(path)
    assert d["family_model"] == "26/2" and d["precision_auto"] == "bf16"
    assert d["simd"] == ["avx2", "fma", "avx512f", "avx512_bf16"]
