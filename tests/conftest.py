"""One render cache for the whole test session: the end-to-end and deployment tests all replay the same short
synthetic scene (urban, seed 11, 4 s), so it is rendered once per run (MMBEV_TEST_CACHE set beforehand reuses a
cache across runs; its key holds the code version, so a stale render is never replayed)."""
import os
import shutil
import tempfile

import pytest

_made = None


_history = None


def pytest_configure(config):
    global _made, _history
    # The meshes the tests start keep no hot spares (watchdog.standby): on a 2-core CI machine six more processes
    # loading torch beside each short scene only slow every test down. tests/e2e/test_faults.py turns them on.
    os.environ.setdefault("MMBEV_WATCHDOG__STANDBY", "[]")
    if not os.environ.get("MMBEV_TEST_CACHE"):
        _made = tempfile.mkdtemp(prefix="mmbev-test-cache-")
        os.environ["MMBEV_TEST_CACHE"] = _made
    # Every control plane the tests start (`mmbev up` in the end-to-end tests included) keeps its config history in
    # a folder of this run, never in the working folder's .mmbev/ (control.data_dir), so no run sees another's.
    if "MMBEV_CONTROL__DATA_DIR" not in os.environ:
        _history = tempfile.mkdtemp(prefix="mmbev-test-history-")
        os.environ["MMBEV_CONTROL__DATA_DIR"] = _history


def pytest_unconfigure(config):
    if _made:
        shutil.rmtree(_made, ignore_errors=True)
        os.environ.pop("MMBEV_TEST_CACHE", None)
    if _history:
        shutil.rmtree(_history, ignore_errors=True)
        os.environ.pop("MMBEV_CONTROL__DATA_DIR", None)


TEST_SCENE = ("sim:urban", 11, 4.0)  # deploy_mesh.SCENE, SEED, DURATION_S and tests/e2e replay this one


@pytest.fixture(scope="session")
def scene_source():
    """The short test scene, rendered once per run into MMBEV_TEST_CACHE: its open Source (`.dataroot` is the
    exported nuScenes-format folder, replayable as `--source nuscenes:ROOT`)."""
    from mmbev.stages.ingest.sources import open_source
    return open_source(*TEST_SCENE, os.environ["MMBEV_TEST_CACHE"])


@pytest.fixture(scope="session")
def scene_cache(scene_source):
    """The render cache holding the test scene (the deployment tests pass it as MMBEV_SIM__CACHE_DIR)."""
    return os.environ["MMBEV_TEST_CACHE"]
