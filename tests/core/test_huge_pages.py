"""empty_huge_pages: exact-size storage, in huge pages where Linux offers them, and the stacked
experts' weights allocated through it."""

from __future__ import annotations

import gc
import math
from pathlib import Path

import pytest
import torch

from mof_core.models import huge_pages
from mof_core.models.huge_pages import HUGE_PAGE_MIN_BYTES, empty_huge_pages
from mof_core.policy.inference import weights_bytes

THP = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def _thp_mode() -> str:
    try:
        return THP.read_text().split("[", 1)[1].split("]", 1)[0]
    except (OSError, IndexError):
        return "unavailable"


def _anon_huge_kib(address: int) -> int:
    """AnonHugePages of the mapping of /proc/self/smaps that holds `address` (KiB)."""
    inside = False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split()[0]
        if "-" in head and all(c in "0123456789abcdef-" for c in head):
            lo, hi = (int(v, 16) for v in head.split("-"))
            inside = lo <= address < hi
        elif inside and line.startswith("AnonHugePages:"):
            return int(line.split()[1])
    return 0


def test_storage_is_exactly_the_tensor_and_outlives_its_mapping() -> None:
    t = empty_huge_pages((3, 1024, 1536), torch.bfloat16)  # 9 MiB
    assert t.shape == (3, 1024, 1536) and t.dtype == torch.bfloat16 and t.is_contiguous()
    assert t.untyped_storage().nbytes() == 3 * 1024 * 1536 * 2  # nothing over-allocated
    gc.collect()  # the mmap object is referenced by the tensor only
    t.fill_(1.5)
    assert float(t.float().sum()) == 1.5 * t.numel()
    small = empty_huge_pages((10, 10), torch.float32)
    assert small.shape == (10, 10) and small.untyped_storage().nbytes() == 400


@pytest.mark.skipif(_thp_mode() not in ("always", "madvise"), reason="transparent huge pages are not offered here")
def test_the_memory_is_in_huge_pages() -> None:
    t = empty_huge_pages((16 << 20,), torch.uint8)
    t.fill_(7)  # first touch: the faults take huge pages because the advice came first
    assert _anon_huge_kib(t.data_ptr()) >= 8 << 10  # at least half of the 16 MiB
    plain = torch.empty(16 << 20, dtype=torch.uint8)
    plain.fill_(7)
    if _thp_mode() == "madvise":  # torch's allocator does not ask; only the advised tensor has them
        assert _anon_huge_kib(plain.data_ptr()) == 0


def test_disabled_by_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOF_DISABLE_HUGE_PAGES", "1")
    assert not huge_pages.huge_pages_enabled()
    t = empty_huge_pages((HUGE_PAGE_MIN_BYTES // 4,), torch.float32)
    assert t.numel() == HUGE_PAGE_MIN_BYTES // 4
    monkeypatch.setenv("MOF_DISABLE_HUGE_PAGES", "0")
    assert huge_pages.huge_pages_enabled() == hasattr(__import__("mmap"), "MADV_HUGEPAGE")


def test_stacked_weights_are_allocated_in_huge_pages_and_counted_once(monkeypatch: pytest.MonkeyPatch) -> None:
    from mof_core.models.batched import StackedUnet1D
    from mof_core.models.unet1d import ConditionalUnet1D

    calls: list[tuple[tuple[int, ...], torch.dtype]] = []
    real = huge_pages.empty_huge_pages

    def spy(shape, dtype):  # type: ignore[no-untyped-def]
        calls.append((tuple(shape), dtype))
        return real(shape, dtype)

    monkeypatch.setattr("mof_core.models.batched.empty_huge_pages", spy)
    torch.manual_seed(0)
    # the middle blocks' (512, 512, 5) convolutions stack to 15.7 MB: above HUGE_PAGE_MIN_BYTES
    nets = [ConditionalUnet1D(input_dim=20, global_cond_dim=24, down_dims=(64, 512)) for _ in range(3)]
    stacked = StackedUnet1D(nets)
    x, c = torch.randn(3, 1, 16, 20), torch.randn(3, 1, 24)
    with torch.no_grad():
        ref = stacked(x, 5, c)  # the first build allocates the stacked storage
        n_fp32 = len(calls)
        assert n_fp32 > 0 and all(dt == torch.float32 for _, dt in calls)
        stacked.bind(torch.bfloat16)
        assert len(calls) > n_fp32 and all(dt == torch.bfloat16 for _, dt in calls[n_fp32:])
        assert any(math.prod(shape) * 2 >= HUGE_PAGE_MIN_BYTES for shape, _ in calls[n_fp32:])
        assert weights_bytes(torch.nn.ModuleList(nets)) == stacked.stacked_bytes()  # one copy, exact bytes
        assert float((stacked(x, 5, c) - ref).abs().max() / ref.abs().max()) < 0.03
