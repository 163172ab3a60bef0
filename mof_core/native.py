"""C built on the user's machine: compile a source once, cache the library, load it with ctypes.

The policy's kernels (`mof_core.models.skinny_gemm`, `mof_core.models.fused_norm`) and the
controller's cycle arithmetic (`mof_core.control.native_cycle`) are C sources kept in Python strings.
Each is compiled on first use with the system C compiler (``$CC``, else ``cc``, else ``gcc``)
into ``$MOF_KERNEL_CACHE`` (default ``~/.cache/mof/kernels``; a per-user temp directory when
that cannot be written) under a key that hashes the source, the flags, the compiler's
``--version`` and the CPU (`cpu_identity`: ``-march=native`` builds for the CPU it runs on, so
a home shared between machines must not hand one CPU's binary to another, where it can die with
an illegal instruction). ``MOF_DISABLE_KERNEL`` set to anything turns every such library off;
its callers then run their reference path (torch, numpy). No torch here: the controller imports
this module.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

#: the environment variable that turns every compiled library off
DISABLE_VARIABLE = "MOF_DISABLE_KERNEL"


def cache_dir() -> Path:
    """``$MOF_KERNEL_CACHE``, default ``~/.cache/mof/kernels``."""
    return Path(os.environ.get("MOF_KERNEL_CACHE", Path.home() / ".cache" / "mof" / "kernels"))


def writable_cache_dir() -> Path:
    """The cache dir, or a per-user temp dir when it cannot be created (read-only home)."""
    for d in (cache_dir(), Path(tempfile.gettempdir()) / f"mof-kernels-{os.getuid()}"):
        try:
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            continue
    raise RuntimeError(f"no writable directory for the compiled kernel (tried {cache_dir()})")


def first_processor(cpuinfo: str | None) -> dict[str, str]:
    """/proc/cpuinfo's first processor as lower-case key → value (``cpuinfo`` its text, read here
    when None; unreadable → empty)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.strip().split("\n\n", 1)[0].splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip().lower(), value.strip())
    return fields


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """The feature flags of /proc/cpuinfo's first processor (``flags``; ``Features`` on ARM);
    ``cpuinfo`` is the file's text (read here when None); unreadable → no flag."""
    fields = first_processor(cpuinfo)
    return frozenset(fields.get("flags", fields.get("features", "")).split())


def cpu_identity(cpuinfo: str | None = None) -> str:
    """What ``-march=native`` depends on: the machine, and of /proc/cpuinfo's first processor
    the vendor, family, model, model name and the sorted feature flags (``flags``; ``Features``
    on ARM). ``cpuinfo`` is the file's text (read here when None); unreadable → the machine only."""
    fields = first_processor(cpuinfo)
    parts = [platform.machine()]
    for key in ("vendor_id", "cpu family", "model", "model name", "cpu implementer", "cpu part"):
        parts.append(f"{key}={fields.get(key, '')}")
    flags = fields.get("flags", fields.get("features", ""))
    parts.append("flags=" + " ".join(sorted(set(flags.split()))))
    return "; ".join(parts)


def cache_key(source: str, flags: Sequence[str], compiler_version: str, cpu: str | None = None) -> str:
    """A compiled library's cache key: a hash of the source, the flags, the compiler's
    ``--version`` and the CPU (`cpu_identity`, read here when None)."""
    cpu = cpu_identity() if cpu is None else cpu
    return hashlib.sha256("\0".join([source, " ".join(flags), compiler_version, cpu]).encode()).hexdigest()[:16]


def compiler() -> tuple[str, str]:
    """(path, ``--version`` output) of the C compiler; RuntimeError when there is none."""
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler (cc / gcc) on PATH")
    return cc, subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout


def build(source: str, name: str, flags: Sequence[str], symbols: Mapping[str, tuple[Sequence[type], type | None]]) -> ctypes.CDLL:
    """Compile ``source`` with ``flags`` into the cache as ``{name}_{key}.so`` unless it is there,
    load it and type each of ``symbols`` (name → (argtypes, restype)). RuntimeError without a
    compiler or when the compilation fails (its first 500 characters of stderr)."""
    cc, version = compiler()
    key = cache_key(source, flags, version)
    target = writable_cache_dir() / f"{name}_{key}.so"
    if not target.exists():
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            src = Path(tmp) / "kernel.c"
            src.write_text(source)
            out = Path(tmp) / "kernel.so"
            proc = subprocess.run([cc, *flags, str(src), "-o", str(out)], capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                raise RuntimeError(f"compiling {name} failed: {proc.stderr.strip()[:500]}")
            os.replace(out, target)  # atomic: concurrent builders race harmlessly
    lib = ctypes.CDLL(str(target))
    for symbol, (argtypes, restype) in symbols.items():
        fn = getattr(lib, symbol)
        fn.argtypes = list(argtypes)
        fn.restype = restype
    return lib


class LazyLibrary:
    """A library made by ``builder`` (a `build` call) on first use, once per process
    (thread-safe). ``MOF_DISABLE_KERNEL`` or a failed build leaves it unavailable, with the
    reason kept: callers then run their reference path."""

    def __init__(self, builder: Callable[[], ctypes.CDLL]) -> None:
        self._builder = builder
        self._lock = threading.Lock()
        self._lib: ctypes.CDLL | None = None
        self._error: str | None = None

    def library(self) -> ctypes.CDLL | None:
        """The loaded library, or None when it cannot run here (`error` says why)."""
        if self._lib is not None or self._error is not None:
            return self._lib
        with self._lock:
            if self._lib is None and self._error is None:
                if os.environ.get(DISABLE_VARIABLE):
                    self._error = f"disabled by {DISABLE_VARIABLE}"
                else:
                    try:
                        self._lib = self._builder()
                    except (RuntimeError, OSError) as exc:
                        self._error = str(exc)
        return self._lib

    @property
    def error(self) -> str:
        """Why `library` is None ("" while it is not, or before the first `library` call)."""
        return self._error or ""
