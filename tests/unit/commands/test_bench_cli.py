"""`mmbev bench --quick`: one scene window through two configurations (the in-process chain of the services' stage
steps), the report, JSON and figures it writes, and the scene-list parser."""
import argparse
import json
from types import SimpleNamespace

import pytest

from mmbev.commands import bench as bench_cli


def test_scene_list_parses_windows_and_refuses_bad_items():
    assert bench_cli.parse_scenes("urban:3, crossing:2@130") == [("urban", 3, 9), ("crossing", 2, 130)]
    for bad in ("urban", "urban:x", "urban:3@2", ":3", ""):
        with pytest.raises(ValueError):
            bench_cli.parse_scenes(bad)


def test_quick_bench_writes_report_json_and_figures(tmp_path):
    p = argparse.ArgumentParser()
    bench_cli.add_arguments(p)
    args = p.parse_args(["--out", str(tmp_path), "--quick", "--frames", "4", "--profiles", "dense,mmbev",
                         "--scenes", "crossing:2@130"])
    assert bench_cli.run(args) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    for key in ("roi_frame_speedup", "geom_recall_min", "safety_drop_pp", "mandatory_latency_fraction",
                "e2e_mean_speedup", "mandatory_roi_coverage_min"):
        assert key in doc
    frames = doc["frames"]
    assert [f["profile"] for f in frames] == ["dense"] * 4 + ["mmbev"] * 4
    assert {f["scene"] for f in frames} == {"crossing:2@130"}
    dense, mm = frames[:4], frames[4:]
    assert all(f["kind"] == "full" for f in dense)
    # as in the services: the first frame runs before any plan (a full pass), the coordinator's first plan is a
    # keyframe, and once its cache holds detections the frames are ROI frames
    assert [f["kind"] for f in mm[:2]] == ["full", "keyframe"] and any(f["kind"] == "roi" for f in mm[2:])
    # both configurations are scored on the same ground truth
    assert [f["matched"]["all"][1] for f in dense] == [f["matched"]["all"][1] for f in mm]
    # the selector never leaves a mandatory object of the previous frames' cache outside the ROIs: in this window
    # every geometry- and safety-critical object is inside them
    for f in mm:
        for b in ("geometry_critical", "safety_critical"):
            assert f["in_rois"][b] == f["matched"][b][1]
    assert doc["mandatory_roi_coverage_min"] == pytest.approx(1.0)
    report = (tmp_path / "report.md").read_text()
    assert "| mmbev |" in report and "in ROIs" in report
    for png in ("accuracy_vs_latency.png", "latency_split.png", "tradeoff.png"):
        assert (tmp_path / png).stat().st_size > 1000


def test_mesh_table_takes_the_median_of_its_runs_and_keeps_each_run(monkeypatch, tmp_path):
    """--mesh-repeats: the table's figures are medians over the interleaved runs (a loaded 2-core machine varies
    from run to run), every run stays in the JSON, and the runs alternate between configurations."""
    import mmbev.mesh.run as mesh_mod
    calls = []
    e2e = {"dense": [9.0, 30.0, 12.0], "mmbev": [0.5, 0.4, 2.0]}

    def fake_run_up(opts, **_):
        profile = opts.profile
        k = sum(1 for c in calls if c == profile)
        calls.append(profile)
        with open(opts.frames_path, "w") as f:
            f.write(json.dumps({"mandatory_latency_s": e2e[profile][k] / 2}) + "\n")
        return {"frames": 10 + k, "frames_live": 5 + k, "e2e_mean_s": e2e[profile][k], "e2e_p95_s": 2 * e2e[profile][k],
                "roi_frames": k, "lidar_only_frames": 0, "restarts": {"sync": 0, "fusion_head": k}}
    monkeypatch.setattr(mesh_mod, "run_up", fake_run_up)
    rendered = []  # the scene is rendered into the cache once, before any timed run
    monkeypatch.setattr("mmbev.stages.ingest.sources.open_source",
                        lambda spec, seed, dur, cache, sim=None, stream=False: rendered.append((spec, seed, dur, stream))
                        or SimpleNamespace(close=lambda: None))
    table = bench_cli.run_mesh(tmp_path, "urban:11", 4.0, repeats=3, profiles=("dense", "mmbev"))
    assert rendered == [("sim:urban", 11, 4.0, False)]
    assert calls == ["dense", "mmbev"] * 3
    assert table["dense"]["e2e_mean_s"] == 12.0 and table["mmbev"]["e2e_mean_s"] == 0.5
    assert table["dense"]["frames"] == 11 and isinstance(table["dense"]["frames"], int)
    assert table["mmbev"]["mandatory_mean_s"] == 0.25 and table["mmbev"]["repeats"] == 3
    assert [r["e2e_mean_s"] for r in table["dense"]["runs"]] == e2e["dense"]
    assert table["dense"]["restarts"] == 1 and [r["restarts"] for r in table["dense"]["runs"]] == [0, 1, 2]
    h = bench_cli.headlines({}, table)
    assert h["e2e_mean_speedup"] == pytest.approx(24.0) and h["frames_ratio"] == pytest.approx(1.0)
