"""`mmbev demo --baselines`: the scene is rendered into the cache before the first run, so MM-BEV does not play it
while it renders (on 2 cores its clock fell 11.6 s behind over 30 s) and the baselines after it on the cache."""
from __future__ import annotations

import argparse

import pytest

from mmbev.commands import demo


def _args(tmp_path, baselines: str):
    p = argparse.ArgumentParser()
    demo.add_arguments(p)
    return p.parse_args(["--out", str(tmp_path / "demo"), "--baselines", baselines, "--duration", "5"])


@pytest.mark.parametrize("baselines, rendered", [("dense,scheduler-only", True), ("", False)])
def test_the_scene_is_cached_before_the_first_run_when_there_are_baselines(tmp_path, monkeypatch, baselines,
                                                                           rendered):
    calls = []

    class FakeSource:
        def close(self):
            calls.append("closed")

    def fake_open_source(spec, seed, duration_s, cache_dir, sim=None, stream=False):
        calls.append(("render", spec, seed, duration_s, stream))
        return FakeSource()

    def fake_run_up(opts, **kw):
        calls.append(("run", opts.source, opts.seed))
        raise ValueError("stop here")  # demo.run reports it and returns 2

    import mmbev.mesh.run as processes
    import mmbev.stages.ingest.sources as sources
    monkeypatch.setattr(sources, "open_source", fake_open_source)
    monkeypatch.setattr(processes, "run_up", fake_run_up)
    assert demo.run(_args(tmp_path, baselines)) == 2
    if rendered:
        assert calls == [("render", "sim:urban", 7, 5.0, False), "closed", ("run", "sim:urban", 7)]
    else:
        assert calls == [("run", "sim:urban", 7)]
