"""mmbev.model.backends: the detector's dense subgraphs exported to ONNX and run by ONNX Runtime give what eager
PyTorch gives, on every path the mesh runs (dense, ROI crops at full and half resolution, the lane's spans, the
sparse decode's windows); the device / precision / backend settings and their errors; fp16 autocast."""
import json

import numpy as np
import pytest
import torch

from mmbev.core.sensors import load_rig
from mmbev.model import backends
from mmbev.model.detector import Detector, SparseDecoder
from mmbev.coordinator.crops import CropPlan

ort = pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install 'mmbev[onnx]')")

# fp32 through a different kernel library: differences are float rounding, far below what changes a box
TOL = 2e-3


def _points(n=8000, seed=0):
    rng = np.random.default_rng(seed)
    centers = rng.uniform(-40, 40, (30, 2))
    pts = np.vstack([np.hstack([c + rng.normal(0, 0.8, (n // 30, 2)), rng.uniform(0, 1.8, (n // 30, 1)),
                                rng.uniform(0, 255, (n // 30, 1)), -0.05 * rng.integers(0, 5, (n // 30, 1))])
                     for c in centers])
    return pts.astype(np.float32)


def _images(det, rig, seed=0):
    rng = np.random.default_rng(seed)
    h, w = det.cfg.image_height, det.cfg.image_width
    return {ch: rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for ch in rig.cameras}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("engines")
    eager = Detector("fusion", threads=1)
    onnx = Detector("fusion", threads=1, backend="onnxruntime", engine_dir=str(folder))
    return eager, onnx, folder


def _maxdiff(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float32) - np.asarray(b, np.float32))))


def _reldiff(a, b):
    """Max difference relative to the map's largest value: features cross as float16, whose step at a value of
    64 is 0.06, so an absolute bound would only measure the wire's rounding."""
    return _maxdiff(a, b) / max(float(np.max(np.abs(np.asarray(a, np.float32)))), 1e-6)


def test_export_writes_every_subgraph_with_a_manifest(pair):
    _, onnx, folder = pair
    assert onnx.backend["backend"] == "onnxruntime" and onnx.backend["provider"] == "CPUExecutionProvider"
    assert sorted(onnx.model.engines) == sorted(backends.SUBGRAPHS)
    (sub,) = [p for p in folder.iterdir() if p.is_dir()]
    manifest = json.loads((sub / backends.MANIFEST).read_text())
    assert manifest["kind"] == "fusion" and manifest["opset"] == backends.OPSET
    for name in backends.SUBGRAPHS:
        import onnx as onnx_lib
        onnx_lib.checker.check_model(str(sub / manifest["subgraphs"][name]["file"]))
        assert manifest["trt_profiles"][name]["min"] <= manifest["trt_profiles"][name]["max"]


def test_each_subgraph_matches_pytorch(pair):
    eager, onnx, _ = pair
    diffs = {}
    with torch.no_grad():
        for name, (module, x, _, outs, _) in backends.subgraph_specs(eager.model).items():
            want = module(x)
            got = onnx.model.engines[name](x)
            if name == "head":
                for k, w in zip(outs, want):
                    diffs[f"head.{k}"] = _maxdiff(got[k], w)
            else:
                diffs[name] = _maxdiff(got, want)
    print("max |onnxruntime - torch| per output:", {k: f"{v:.1e}" for k, v in diffs.items()})
    assert max(diffs.values()) < TOL, diffs


def test_stage_outputs_and_boxes_match_on_every_path(pair):
    eager, onnx, _ = pair
    rig = load_rig()
    pts, images = _points(), _images(eager, rig)
    lid_e, lid_o = eager.lidar_features(pts), onnx.lidar_features(pts)
    assert _reldiff(lid_e, lid_o) < 2e-3  # float16 on the wire
    cam_e, cam_o = eager.camera_features(images, rig), onnx.camera_features(images, rig)
    assert _reldiff(cam_e, cam_o) < 2e-3
    # ROI crops: a shared shape at full resolution and at half (downsample 2)
    unit = eager.cfg.feature_stride * 2
    for ds, shape in ((1, (64, 96)), (2, (unit * 2, unit * 4))):
        offs = np.array([[16 * k, 16] for k in range(6)])
        plan = CropPlan(shape, offs, np.ones(6, bool), ds)
        a, b = eager.camera_features(images, rig, crop_plan=plan), onnx.camera_features(images, rig, crop_plan=plan)
        assert a.any() and _reldiff(a, b) < 2e-3, (ds, _reldiff(a, b))
    # the mandatory lane's spans
    spans = [(40, 64, 50, 78), (80, 100, 10, 30)]
    assert _maxdiff(eager.lidar_features_spans(pts, spans), onnx.lidar_features_spans(pts, spans)) < TOL
    # dense decode and the sparse decode's windows: the same boxes
    for windows in (None, [(50, 70, 50, 80), (10, 30, 90, 110)]):
        boxes = []
        for det, lid, cam in ((eager, lid_e, cam_e), (onnx, lid_e, cam_e)):
            if windows is None:
                boxes.append(det.decode(lid, cam, score_threshold=0.05))
            else:
                dec = SparseDecoder(det, lid, cam)
                dec.add(windows)
                boxes.append(dec.boxes(0.05))
        a, b = boxes
        assert len(a) == len(b) > 0, (windows, len(a), len(b))
        assert np.allclose([x.score for x in a], [x.score for x in b], atol=TOL)
        assert np.allclose([x.center for x in a], [x.center for x in b], atol=1e-2)


def test_lidar_model_exports_without_a_camera_subgraph(tmp_path):
    det = Detector("lidar", threads=1, backend="onnxruntime", engine_dir=str(tmp_path))
    assert "camera" not in det.model.engines and sorted(det.model.engines) == ["bev", "head", "lidar_bev", "pfn"]
    eager = Detector("lidar", threads=1)
    pts = _points(seed=3)
    a = eager.decode(eager.lidar_features(pts), score_threshold=0.05)
    b = det.decode(det.lidar_features(pts), score_threshold=0.05)
    assert len(a) == len(b) and np.allclose([x.score for x in a], [x.score for x in b], atol=TOL)


def test_device_and_precision_settings():
    cpu = torch.device("cpu")
    assert backends.resolve_device("cpu") == cpu
    assert backends.resolve_device("auto") == (torch.device("cuda:0") if torch.cuda.is_available() else cpu)
    with pytest.raises(backends.BackendError, match="use auto, cpu, cuda or cuda:N"):
        backends.resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(backends.BackendError, match="sees no CUDA device"):
            backends.resolve_device("cuda:1")
    assert backends.resolve_precision("auto", cpu) == "fp32"
    assert backends.resolve_precision("auto", torch.device("cuda:0")) == "fp16"
    with pytest.raises(backends.BackendError, match="int8 needs detector.backend tensorrt"):
        backends.resolve_precision("int8", cpu, "onnxruntime")


def test_tensorrt_without_its_provider_says_so(tmp_path):
    if "TensorrtExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has TensorRT")
    with pytest.raises(backends.BackendError, match="has no TensorrtExecutionProvider"):
        Detector("lidar", threads=1, backend="tensorrt", engine_dir=str(tmp_path))


def test_config_refuses_int8_without_tensorrt():
    from mmbev.config.schema import ConfigError, load_config
    with pytest.raises(ConfigError, match="int8 needs backend tensorrt"):
        load_config(overrides={"detector": {"precision": "int8", "backend": "onnxruntime"}})
    with pytest.raises(ConfigError, match="device"):
        load_config(overrides={"detector": {"device": "tpu"}})


def test_fp16_autocast_keeps_the_boxes():
    """Half precision as the torch backend runs it (autocast: convs in fp16, pools and heads out in fp32), here on
    the CPU: the same boxes as fp32 within fp16 rounding. The accuracy check over the held-out scenes is
    `mmbev eval --model-only --precision fp16` (the issue 15 note)."""
    fp32 = Detector("lidar", threads=1)
    fp16 = Detector("lidar", threads=1, precision="fp16")
    assert fp16.precision == "fp16"
    pts = _points(seed=5)
    pts = pts[(np.abs(pts[:, 0]) < 14) & (np.abs(pts[:, 1]) < 14)]  # the window below: CPU half is slow
    window = [(44, 84, 44, 84)]
    boxes = []
    for det in (fp32, fp16):
        dec = SparseDecoder(det, det.lidar_features(pts), None)
        dec.add(window)
        boxes.append(dec.boxes(0.1))
    a, b = boxes
    assert len(a) > 0 and abs(len(a) - len(b)) <= max(1, len(a) // 10)
    near = [min(np.linalg.norm(x.center[:2] - y.center[:2]) for y in b) for x in a if b]
    assert np.median(near) < 0.2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here (the GPU path runs on a GPU machine)")
def test_cuda_matches_cpu():
    cpu, gpu = Detector("fusion", threads=1), Detector("fusion", device="cuda", precision="fp32")
    rig = load_rig()
    pts, images = _points(), _images(cpu, rig)
    assert _reldiff(cpu.lidar_features(pts), gpu.lidar_features(pts)) < 2e-3
    assert _reldiff(cpu.camera_features(images, rig), gpu.camera_features(images, rig)) < 2e-3


def test_the_onnx_command_exports_checks_calibrates_and_prints_trtexec(tmp_path, capsys):
    """`mmbev onnx --model lidar --calibrate 1 --trtexec`: the report's differences, one calibration table per
    subgraph (what the TensorRT provider reads for INT8), a trtexec line per subgraph with its shape range."""
    import argparse
    from mmbev.commands import onnx as cmd
    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    args = p.parse_args(["--model", "lidar", "--engine-dir", str(tmp_path / "engines"), "--calibrate", "1",
                         "--trtexec", "--out", str(tmp_path / "out")])
    assert cmd.run(args) == 0
    report = json.loads((tmp_path / "out" / "onnx-report.json").read_text())["models"]["lidar"]
    assert max(report["max_abs_diff"].values()) < TOL and "head.heatmap" in report["max_abs_diff"]
    trt = tmp_path / "engines" / next(p.name for p in (tmp_path / "engines").iterdir()) / "trt"
    for name in ("pfn", "lidar_bev", "bev", "head"):
        table = json.loads((trt / f"calibration-{name}.json").read_text())
        assert table and (trt / f"calibration-{name}.flatbuffers").stat().st_size > 0
        assert report["calibration"][name]["samples"] > 0
    cmds = [c for c in report["trtexec"] if "--fp16 --saveEngine" in c]
    assert len(cmds) == 4 and all("--minShapes=" in c and "--maxShapes=" in c for c in cmds)
    assert "| head.heatmap |" in capsys.readouterr().out


def test_fp16_emulation_rounds_like_half_precision():
    """backends.emulate_fp16 (the held-out accuracy check of fp16 on a CPU): a convolution's output is what fp16
    weights and inputs give, and an activation beyond fp16's range overflows as it would on the GPU."""
    conv = torch.nn.Conv2d(3, 4, 3, padding=1)
    x = torch.randn(1, 3, 8, 8)
    want = torch.nn.functional.conv2d(x.half().float(), conv.weight.half().float(), conv.bias.half().float(),
                                      padding=1).half().float()
    backends.emulate_fp16(conv)
    assert torch.equal(conv(x), want)
    lin = backends.emulate_fp16(torch.nn.Linear(2, 1))
    with torch.no_grad():
        lin.weight.fill_(1.0)
        lin.bias.zero_()
    assert torch.isinf(lin(torch.tensor([[40000.0, 40000.0]]))).all()  # 80000 > 65504
