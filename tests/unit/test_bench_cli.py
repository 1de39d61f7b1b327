"""`mmbev bench --quick`: one scene window through two configurations, the report, JSON and figures it writes,
and the scene-list parser."""
import argparse
import json

import pytest

from mmbev import bench_cli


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
    assert mm[0]["kind"] == "keyframe" and any(f["kind"] == "roi" for f in mm)  # cache filled -> ROI frames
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
