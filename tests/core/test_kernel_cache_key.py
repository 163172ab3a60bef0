"""The skinny-GEMM kernel is built with -march=native, so its cache key must name the CPU: two
machines sharing a home (and so ~/.cache) with different CPUs get different files, one CPU gets
one file."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from mof_core.models import skinny_gemm

SAPPHIRE = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 143
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx2 avx512f avx512_bf16 amx_tile

processor\t: 1
vendor_id\t: GenuineIntel
model name\t: ignored: only the first processor counts
flags\t\t: fpu
"""


def test_the_key_changes_with_the_cpu_and_only_with_what_matters() -> None:
    base = skinny_gemm.cpu_identity(SAPPHIRE)
    assert "avx512_bf16" in base and "Platinum 8480+" in base and "ignored" not in base
    key = skinny_gemm.kernel_cache_key("src", "gcc 13", base)
    assert key == skinny_gemm.kernel_cache_key("src", "gcc 13", skinny_gemm.cpu_identity(SAPPHIRE))
    fewer_flags = skinny_gemm.cpu_identity(SAPPHIRE.replace(" avx512_bf16 amx_tile", "", 1))  # e.g. an Ice Lake
    other_model = skinny_gemm.cpu_identity(SAPPHIRE.replace("Platinum 8480+", "Gold 6338", 1))
    other_family = skinny_gemm.cpu_identity(SAPPHIRE.replace("model\t\t: 143", "model\t\t: 106", 1))
    reordered = skinny_gemm.cpu_identity(SAPPHIRE.replace("fpu sse2 avx2", "avx2 fpu sse2", 1))
    keys = {skinny_gemm.kernel_cache_key("src", "gcc 13", cpu) for cpu in (fewer_flags, other_model, other_family)}
    assert key not in keys and len(keys) == 3
    assert skinny_gemm.kernel_cache_key("src", "gcc 13", reordered) == key  # a set of flags, not a sequence
    assert skinny_gemm.kernel_cache_key("src", "gcc 14", base) != key
    assert skinny_gemm.kernel_cache_key("src2", "gcc 13", base) != key


def test_this_machines_identity_is_read_from_proc_cpuinfo() -> None:
    text = Path("/proc/cpuinfo").read_text()
    me = skinny_gemm.cpu_identity()
    assert me == skinny_gemm.cpu_identity(text)
    first_flags = next(line for line in text.splitlines() if line.startswith(("flags", "Features")))
    assert all(flag in me for flag in first_flags.split(":", 1)[1].split())
    assert skinny_gemm.kernel_cache_key("src", "cc") == skinny_gemm.kernel_cache_key("src", "cc", me)


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
@pytest.mark.skipif(skinny_gemm.simd_level() is None, reason="the kernel needs AVX-512F or AVX2 with FMA")
def test_the_built_library_is_named_by_the_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOF_KERNEL_CACHE", str(tmp_path))
    skinny_gemm._build()
    built = sorted(p.name for p in tmp_path.glob("*.so"))
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    assert cc is not None
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout
    assert built == [f"mof_batched_linear_{skinny_gemm.kernel_cache_key(skinny_gemm._SOURCE, version)}.so"]
    # another CPU (the fake one above, not this machine's) looks for another file
    if skinny_gemm.cpu_identity() != skinny_gemm.cpu_identity(SAPPHIRE):
        other = skinny_gemm.kernel_cache_key(skinny_gemm._SOURCE, version, skinny_gemm.cpu_identity(SAPPHIRE))
        assert f"mof_batched_linear_{other}.so" not in built


def test_simd_level_is_read_from_the_first_processors_flags() -> None:
    assert skinny_gemm.simd_level(SAPPHIRE) == "avx512"
    zen3 = SAPPHIRE.replace(" avx512f avx512_bf16 amx_tile", " fma", 1)
    assert "avx512f" not in skinny_gemm.cpu_flags(zen3) and skinny_gemm.simd_level(zen3) == "avx2"
    assert skinny_gemm.simd_level(zen3.replace(" fma", "", 1)) is None  # AVX2 without FMA: no branch compiles
    assert skinny_gemm.simd_level("") is None


def test_native_bf16_is_read_from_the_first_processors_flags() -> None:
    # Sapphire Rapids has AVX512_BF16 and AMX; the same text without them is an Ice Lake
    assert skinny_gemm.native_bf16(SAPPHIRE)
    assert "avx512f" in skinny_gemm.cpu_flags(SAPPHIRE)
    ice_lake = SAPPHIRE.replace(" avx512_bf16 amx_tile", "", 1).replace(" amx_bf16", "")
    assert not skinny_gemm.native_bf16(ice_lake) and "avx512f" in skinny_gemm.cpu_flags(ice_lake)
    assert skinny_gemm.cpu_flags("") == frozenset() and not skinny_gemm.native_bf16("")


def test_bf16_kernel_limits_follow_the_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    # with bf16 arithmetic torch's product takes 16 rows and short reductions; without, the kernel
    monkeypatch.setattr(skinny_gemm, "_NATIVE_BF16", True)
    assert skinny_gemm.bf16_kernel_limits() == (skinny_gemm.MAX_ROWS_BF16, skinny_gemm.MIN_REDUCTION) == (8, 512)
    monkeypatch.setattr(skinny_gemm, "_NATIVE_BF16", False)
    assert skinny_gemm.bf16_kernel_limits() == (16, 1)
