"""The process's memory allocator: keep freed activation buffers for reuse instead of returning them to the kernel.

PyTorch's CPU tensors come from the C library's `malloc`. glibc serves a request above its mmap threshold (128 KiB
at first, raised dynamically up to the largest block freed so far) with a fresh `mmap` and returns it with `munmap`
on free, and it trims the top of its heap back to the kernel past a 128 KiB trim threshold. A planning step
allocates and frees hundreds of activation tensors of 0.1–2 MB (one lane-encoder activation is [64, 70, 128] floats),
so with the defaults most of them are new pages: every one is faulted in and zeroed by the kernel before the
operator writes it, and an element-wise operator (GELU, layer norm, a residual add, the bias copy of a linear layer)
then costs several times its arithmetic. `tune_malloc` sets glibc's `M_MMAP_THRESHOLD` to its maximum (32 MiB on
64-bit) and `M_TRIM_THRESHOLD` to 1 GiB with `mallopt`, so freed buffers stay in the heap and the next step reuses
them (the memory a process holds grows by the size of one step's largest working set, once). Another allocator
loaded with `LD_PRELOAD` (tcmalloc, jemalloc) keeps its own caches; `tune_malloc` then leaves the process alone.

Applied by every `rapid …` command at start-up and by the planning-step loaders (`policy.policy_step`), so the
nuPlan planners, the harness and the benchmarks run with it. `RAPID_MALLOC=system` keeps the C library's defaults
(e.g. to measure the difference). The numbers of a computation do not change, only the time it takes.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from pathlib import Path
from typing import Optional

M_TRIM_THRESHOLD = -1  # glibc mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024  # glibc's largest mmap threshold on 64-bit (HEAP_MAX_SIZE / 2)
TRIM_THRESHOLD_BYTES = 1024 * 1024 * 1024  # free heap top kept before trimming it back to the kernel
PRELOADED = ("tcmalloc", "jemalloc", "mimalloc")  # allocators that replace malloc through LD_PRELOAD
ENV = "RAPID_MALLOC"  # "tuned" (default) or "system"
MAPS = Path("/proc/self/maps")  # the libraries mapped into this process (Linux)
TCMALLOC = "/usr/lib/x86_64-linux-gnu/libtcmalloc.so.4"  # where Debian's libgoogle-perftools4 installs tcmalloc

_status: Optional[str] = None


def preloaded_allocator(maps: Path = MAPS) -> Optional[str]:
    """"name (path)" of a malloc replacement mapped into this process (tcmalloc, jemalloc, mimalloc), else None
    (also where `maps` cannot be read)."""
    try:
        text = maps.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        fields = line.split()
        path = fields[-1] if len(fields) >= 6 else ""
        for name in PRELOADED:
            if Path(path).name.startswith(f"lib{name}"):
                return f"{name} ({path})"
    return None


def tune_malloc() -> str:
    """Set glibc's mmap and trim thresholds for this process (once); returns what the allocator now is."""
    global _status
    if _status is not None:
        return _status
    choice = os.environ.get(ENV, "tuned").strip().lower()
    if choice not in ("tuned", "system"):
        raise ValueError(f"{ENV} must be 'tuned' or 'system', got {os.environ[ENV]!r}")
    other = preloaded_allocator()
    if other is not None:
        _status = f"{other}, preloaded"
    elif choice == "system":
        _status = f"system malloc (defaults kept: {ENV}=system)"
    elif not sys.platform.startswith("linux"):
        _status = "system malloc (not glibc: unchanged)"
    else:
        _status = _mallopt_glibc()
    return _status


def _mallopt_glibc() -> str:
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return "system malloc (no mallopt: unchanged)"
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    if not ok:
        return "system malloc (mallopt refused: unchanged)"
    return (f"glibc malloc tuned (mmap threshold {MMAP_THRESHOLD_BYTES >> 20} MiB, "
            f"trim threshold {TRIM_THRESHOLD_BYTES >> 20} MiB)")


def allocator_status() -> str:
    """What `tune_malloc` did, without doing it ("not tuned" before the first call)."""
    if _status is not None:
        return _status
    other = preloaded_allocator()
    return f"{other}, preloaded" if other else "system malloc (not tuned)"
