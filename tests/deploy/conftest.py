import os

import pytest


@pytest.fixture(scope="session")
def scene_cache(tmp_path_factory):
    """One render of the short test scene for every deployment test (MMBEV_TEST_CACHE reuses one across runs)."""
    from deploy_mesh import render_source
    d = os.environ.get("MMBEV_TEST_CACHE") or str(tmp_path_factory.mktemp("cache"))
    render_source(d)
    return d
