"""Which memory allocator this process runs on: tcmalloc when preloaded (`LD_PRELOAD`), else glibc's malloc.

The benchmarks print it, since on a CPU the allocator moves the step's time (README, "Latency"). Linux only: the
process's mapped libraries are read from /proc/self/maps; elsewhere the answer is "unknown".
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

TCMALLOC = "/usr/lib/x86_64-linux-gnu/libtcmalloc.so.4"  # where Debian's libgoogle-perftools4 installs it
MAPS = Path("/proc/self/maps")


def tcmalloc_path(maps: Path = MAPS) -> Optional[str]:
    """The tcmalloc library mapped into this process, or None (also None where `maps` cannot be read)."""
    try:
        text = maps.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        path = line.split()[-1] if line.split() else ""
        if "libtcmalloc" in Path(path).name:
            return path
    return None


def allocator_line(maps: Path = MAPS) -> str:
    """One line for a benchmark's header: which allocator, and how to get tcmalloc if it is not loaded."""
    path = tcmalloc_path(maps)
    if path:
        return f"allocator: tcmalloc ({path})"
    if not maps.exists():
        return "allocator: unknown (no /proc/self/maps on this platform)"
    hint = f"LD_PRELOAD={TCMALLOC}" if Path(TCMALLOC).exists() else \
        f"apt-get install libgoogle-perftools4, then LD_PRELOAD={TCMALLOC}"
    return f"allocator: glibc malloc (tcmalloc not loaded; {hint})"
