"""`allocator.tune_malloc`: freed activation buffers are reused instead of being faulted in anew every step."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from rapid_planner import allocator

# One "step" allocates eight 2 MiB activations, writes them and frees them all, as a planning step does; prints the
# status and, for three steps, how many MiB the process's resident memory dropped by at the free (memory handed back
# to the kernel, which the next step must fault in and zero again). glibc's defaults mmap the first step's buffers
# (its first threshold is 128 KiB) and adapt their thresholds to the workload afterwards: the first step always shows
# the difference.
PROBE = """
import os, torch
from rapid_planner.allocator import tune_malloc
status = tune_malloc()
def resident_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
def step():
    xs = [torch.empty(1 << 19).fill_(1.0) for _ in range(8)]
    held = resident_mib()
    del xs
    return held - resident_mib()
print(status); print(" ".join(str(step()) for _ in range(3)))
"""


def _probe(mode: str):
    env = dict(os.environ, **{allocator.ENV: mode})
    env.pop("LD_PRELOAD", None)
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    status, released = out.stdout.strip().splitlines()[-2:]
    return status, [float(v) for v in released.split()]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt and /proc are Linux-only")
def test_tuned_malloc_keeps_freed_buffers_where_the_default_hands_them_back():
    status, released = _probe("tuned")
    assert status.startswith("glibc malloc tuned"), status
    default_status, default_released = _probe("system")
    assert "defaults kept" in default_status
    assert default_released[0] > 8.0, default_released  # the defaults hand most of the 16 MiB back
    assert max(released) < 1.0, released  # tuned: the buffers stay in the heap for the next step, every step


def test_tune_malloc_is_idempotent_and_reports_what_it_did(monkeypatch):
    monkeypatch.setattr(allocator, "_status", None)
    first = allocator.tune_malloc()
    assert allocator.tune_malloc() == first == allocator.allocator_status()


def test_bad_setting_is_an_error(monkeypatch):
    monkeypatch.setattr(allocator, "_status", None)
    monkeypatch.setenv(allocator.ENV, "fast")
    with pytest.raises(ValueError, match="RAPID_MALLOC must be 'tuned' or 'system'"):
        allocator.tune_malloc()
