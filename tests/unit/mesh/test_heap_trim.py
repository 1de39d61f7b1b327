"""HeapTrimmer: a model stage's heap hands its free pages back between frames (glibc), at most once a period."""
import ctypes
import time

import pytest

from mmbev.mesh.resources import HeapTrimmer


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def test_off_and_period():
    assert not HeapTrimmer(0).active and not HeapTrimmer(0).maybe_trim()
    t = HeapTrimmer(0.05)
    if not t.active:
        pytest.skip("not glibc: malloc_trim is not there, the trimmer is a no-op")
    assert not t.maybe_trim(), "the first trim waits one period"
    time.sleep(0.06)
    assert t.maybe_trim() and not t.maybe_trim() and t.trims == 1


def test_trim_returns_a_fragmented_heap_to_the_os():
    t = HeapTrimmer(1e-6)
    if not t.active:
        pytest.skip("not glibc: malloc_trim is not there, the trimmer is a no-op")
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    # 2000 blocks of 64 KiB (under glibc's mmap threshold: they come from the heap), each touched, then all
    # freed but every 100th: the survivors pin the heap, so free() alone keeps ~120 MB of it mapped
    blocks = [libc.malloc(64 << 10) for _ in range(2000)]
    for b in blocks:
        ctypes.memset(b, 1, 64 << 10)
    before = _rss_mb()
    for i, b in enumerate(blocks):
        if i % 100:
            libc.free(b)
    after_free = _rss_mb()
    time.sleep(0.01)
    assert t.maybe_trim()
    after_trim = _rss_mb()
    for b in blocks[::100]:
        libc.free(b)
    assert before - after_free < 40, (before, after_free)  # fragmented: free() gave little back
    assert after_free - after_trim > 80, (before, after_free, after_trim)  # the trim gave the rest back
