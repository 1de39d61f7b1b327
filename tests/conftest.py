"""One render cache for the whole test session: the end-to-end and deployment tests all replay the same short
synthetic scene (urban, seed 11, 4 s), so it is rendered once per run (MMBEV_TEST_CACHE set beforehand reuses a
cache across runs; its key holds the code version, so a stale render is never replayed)."""
import os
import shutil
import tempfile

_made = None


def pytest_configure(config):
    global _made
    if not os.environ.get("MMBEV_TEST_CACHE"):
        _made = tempfile.mkdtemp(prefix="mmbev-test-cache-")
        os.environ["MMBEV_TEST_CACHE"] = _made


def pytest_unconfigure(config):
    if _made:
        shutil.rmtree(_made, ignore_errors=True)
        os.environ.pop("MMBEV_TEST_CACHE", None)
