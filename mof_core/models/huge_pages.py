"""CPU weight storage backed by transparent huge pages (2 MiB) where Linux offers them.

Batch-1 inference streams every expert weight once per denoising step (~0.55 GB a step in bf16
for the paper config), so the skinny products run at the rate one core can pull memory in. With
4 KiB pages that stream crosses a page, and a TLB entry, every 4 KiB; with 2 MiB pages once in
512. Measured on the 2-core CI CPU (one thread, E=4 bf16 weights streamed through the
`skinny_gemm` kernel, 7 distinct weight sets so nothing stays in cache): O=1024, K=5120 from
10.7 to 11.8 GB/s and O=512, K=2560 from 9.2 to 10.6 GB/s.

Most distributions set ``/sys/kernel/mm/transparent_hugepage/enabled`` to ``madvise``: only
memory that asks gets huge pages, and it must ask before its pages are first touched. torch's
CPU allocator does not ask, so `empty_huge_pages` maps the storage itself (an anonymous
``mmap``, which Linux places on a 2 MiB boundary when it is that large), advises
``MADV_HUGEPAGE`` and hands the mapping to torch (``torch.frombuffer``; the tensor keeps the
mapping alive). The storage is exactly the tensor's bytes: nothing is over-allocated, so
`mof_core.policy.inference.weights_bytes` still counts the weights. With THP's ``defrag`` at
``madvise`` (the usual default) the first touch may compact memory to find free 2 MiB pages: a
one-off cost at load time, never in the sampling loop. Where the advice is refused
or unknown (another OS, THP ``never``) the mapping is ordinary memory; ``MOF_DISABLE_HUGE_PAGES=1``
falls back to ``torch.empty`` (for side-by-side timings).
"""

from __future__ import annotations

import math
import mmap
import os
from collections.abc import Sequence

import torch

#: smaller tensors stay with torch's allocator: a huge page is 2 MiB, and below a few of them
#: the advice cannot cover the tensor (biases, norms, small layers)
HUGE_PAGE_MIN_BYTES = 4 << 20


def huge_pages_enabled() -> bool:
    """Whether `empty_huge_pages` asks for huge pages (Linux's ``MADV_HUGEPAGE`` exists, not disabled)."""
    return hasattr(mmap, "MADV_HUGEPAGE") and os.environ.get("MOF_DISABLE_HUGE_PAGES", "") in ("", "0")


def empty_huge_pages(shape: Sequence[int], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised contiguous CPU tensor whose memory is advised to be huge pages (see the
    module docstring); a plain ``torch.empty`` below `HUGE_PAGE_MIN_BYTES` or where not offered."""
    numel = math.prod(shape)
    nbytes = numel * dtype.itemsize
    if nbytes < HUGE_PAGE_MIN_BYTES or not huge_pages_enabled():
        return torch.empty(tuple(shape), dtype=dtype)
    mapping = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    try:
        mapping.madvise(mmap.MADV_HUGEPAGE)
    except OSError:  # THP compiled out or refused: the mapping is still ordinary memory
        pass
    return torch.frombuffer(mapping, dtype=dtype, count=numel).view(tuple(shape))
