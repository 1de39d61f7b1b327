"""`mmbev onnx`: export the detector's dense subgraphs to ONNX (mmbev.model.backends), check them against PyTorch with
ONNX Runtime, time both side by side, print the trtexec builds for a Jetson, and write the INT8 calibration tables.

    mmbev onnx --model fusion                  # export into the engine folder the services use, and check
    mmbev onnx --model all --bench 30          # + eager vs onnxruntime latency per subgraph and per stage call
    mmbev onnx --model fusion --calibrate 24   # + INT8 calibration tables from 24 training-world frames
    mmbev onnx --model fusion --trtexec        # + the trtexec commands (FP16; INT8 timing) for each subgraph

The report goes to OUT/onnx-report.md and .json (OUT: --out, default out/onnx)."""
from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

HELP = "export the detector to ONNX, check it against PyTorch, time it, trtexec builds, INT8 calibration"


def add_arguments(p) -> None:
    p.add_argument("--model", choices=("fusion", "lidar", "all"), default="all")
    p.add_argument("--weights-dir", default="", help="folder holding <model>.pt (default: the shipped weights)")
    p.add_argument("--engine-dir", default="", help="where exports live (default: detector.engine_dir's default)")
    p.add_argument("--bench", type=int, default=0, metavar="N", help="time eager vs onnxruntime, N repeats")
    p.add_argument("--threads", type=int, default=1, help="CPU threads of both (the services run 1)")
    p.add_argument("--device", default="cpu", help="where the bench runs: cpu, cuda, cuda:N (then eager fp16 and "
                                                   "TensorRT, where this onnxruntime has it, are timed too)")
    p.add_argument("--calibrate", type=int, default=0, metavar="N",
                   help="write INT8 calibration tables from N frames of training worlds (TensorRT provider)")
    p.add_argument("--trtexec", action="store_true", help="print trtexec commands for each subgraph")
    p.add_argument("--out", default="out/onnx")


def _timed(fn, n: int) -> dict:
    fn()  # warm
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(1000 * (time.perf_counter() - t0))
    ts.sort()
    return {"median_ms": round(statistics.median(ts), 2), "p95_ms": round(ts[min(len(ts) - 1, int(0.95 * len(ts)))], 2)}


def _inputs(det, seed: int = 0):
    """A realistic frame for the stage calls: a rendered training-world sample (points and six cameras)."""
    from mmbev.training.data import SampleSpec, TRAIN_SEED_START, build_sample, make_world
    world = make_world("urban", TRAIN_SEED_START + seed, det.cfg)
    sample = build_sample(world, SampleSpec("urban", TRAIN_SEED_START + seed, 40, 10), det.cfg)
    return sample


def _stage_calls(det, sample, rig):
    """The calls the mesh makes per frame, on this sample: name -> zero-argument callable."""
    import numpy as np
    from mmbev.model.detector import SparseDecoder
    from mmbev.coordinator.crops import CropPlan
    pts = np.asarray(sample["points"], np.float32)
    calls = {"lidar_encoder (10 sweeps)": lambda: det.lidar_features(pts)}
    lid = det.lidar_features(pts)
    cam = None
    if det.uses_camera:
        images = {ch: np.ascontiguousarray(sample["images"][i][..., ::-1]) for i, ch in enumerate(rig.cameras)}
        cam = det.camera_features(images, rig)
        h, w = det.cfg.image_height, det.cfg.image_width
        plan = CropPlan((h // 2 // 16 * 16, w // 2 // 16 * 16), np.array([[32, 32]] * 6), np.ones(6, bool), 1)
        half = CropPlan((h // 2 // 16 * 16, w // 2 // 16 * 16), np.array([[32, 32]] * 6), np.ones(6, bool), 2)
        calls["camera_encoder dense"] = lambda: det.camera_features(images, rig)
        calls["camera_encoder ROI crops (1/4 of the pixels)"] = lambda: det.camera_features(images, rig, crop_plan=plan)
        calls["camera_encoder ROI crops, half resolution"] = lambda: det.camera_features(images, rig, crop_plan=half)
    calls["fusion_head dense decode"] = lambda: det.decode(lid, cam)
    windows = [(56, 72, 60, 80), (20, 36, 90, 110)]

    def sparse():
        dec = SparseDecoder(det, lid, cam)
        dec.add(windows)
        return dec.boxes()
    calls["fusion_head sparse decode (2 windows)"] = sparse
    spans = [(48, 80, 54, 86)]
    calls["mandatory_lane spans"] = lambda: det.lidar_features_spans(pts, spans)
    return calls


def calibrate(det, folder: Path, n: int) -> dict:
    """Run the PyTorch model on n training-world frames recording every subgraph's inputs, then ONNX Runtime's
    MinMax calibrator per subgraph; writes trt/calibration-<name>.flatbuffers (what the TensorRT provider reads,
    backends.providers) and a .json beside it."""
    import numpy as np
    import torch
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, create_calibrator
    from onnxruntime.quantization.quant_utils import write_calibration_table
    from mmbev.core.sensors import load_rig
    from mmbev.model import backends
    manifest = json.loads((folder / backends.MANIFEST).read_text())
    recorded = {name: [] for name in manifest["subgraphs"]}
    model = det.model
    saved = dict(model.engines)
    torch_fns = {"camera": model.camera_net, "pfn": model.pillars.pfn, "lidar_bev": model.lidar_bev,
                 "bev": model.bev_net, "head": model.head}

    def recorder(name):
        def run(x):
            if len(recorded[name]) < 4 * n:
                recorded[name].append(x.detach().float().cpu().numpy())
            return torch_fns[name](x)
        return run
    model.engines.clear()
    model.engines.update({name: recorder(name) for name in recorded})
    rig = load_rig()
    try:
        for k in range(n):
            sample = _inputs(det, seed=k)
            for call in _stage_calls(det, sample, rig).values():
                call()
    finally:
        model.engines.clear()
        model.engines.update(saved)

    class Reader(CalibrationDataReader):
        def __init__(self, name, arrays):
            self.it = iter([{name: a} for a in arrays])

        def get_next(self):
            return next(self.it, None)

    out = {}
    trt = folder / "trt"
    trt.mkdir(parents=True, exist_ok=True)
    for name, sub in manifest["subgraphs"].items():
        tmp = trt / f".calib-{name}"
        tmp.mkdir(exist_ok=True)
        cal = create_calibrator(folder / sub["file"], augmented_model_path=str(tmp / "augmented.onnx"),
                                calibrate_method=CalibrationMethod.MinMax)
        cal.collect_data(Reader(sub["input"], recorded[name]))
        table = cal.compute_data()
        write_calibration_table(table.data if hasattr(table, "data") else table, dir=str(tmp))
        (tmp / "calibration.flatbuffers").replace(trt / f"calibration-{name}.flatbuffers")
        (tmp / "calibration.json").replace(trt / f"calibration-{name}.json")
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
        tensors = json.loads((trt / f"calibration-{name}.json").read_text())
        out[name] = {"samples": len(recorded[name]), "tensors": len(tensors)}
    return out


def trtexec_commands(folder: Path) -> list[str]:
    from mmbev.model import backends
    manifest = json.loads((folder / backends.MANIFEST).read_text())
    lines = []
    for name, sub in manifest["subgraphs"].items():
        p = manifest["trt_profiles"][name]
        shape = lambda k: f"{p['input']}:{'x'.join(str(v) for v in p[k])}"
        base = (f"trtexec --onnx={folder / sub['file']} --minShapes={shape('min')} --optShapes={shape('opt')} "
                f"--maxShapes={shape('max')}")
        lines.append(f"{base} --fp16 --saveEngine={folder / 'trt' / (name + '.fp16.plan')}")
        lines.append(f"{base} --int8 --fp16   # INT8 timing only: trtexec without a calibrator uses placeholder "
                     f"scales; the calibrated INT8 engines are built by the TensorRT provider from "
                     f"trt/calibration-{name}.flatbuffers")
    return lines


def bench_detectors(kind, weights, args, eager, onnx) -> dict:
    """The variants timed side by side: on the CPU eager and onnxruntime; on CUDA eager fp32 and fp16, onnxruntime's
    CUDA provider and TensorRT fp16 where this onnxruntime has them (a variant that cannot run is left out, said)."""
    from mmbev.model.detector import Detector
    from mmbev.model.backends import BackendError
    if args.device == "cpu":
        return {"eager fp32": eager, "onnxruntime fp32": onnx}
    out = {}
    for label, backend, precision in (("eager fp32", "torch", "fp32"), ("eager fp16", "torch", "fp16"),
                                      ("onnxruntime fp32", "onnxruntime", "fp32"),
                                      ("tensorrt fp16", "tensorrt", "fp16")):
        try:
            out[label] = Detector(kind, weights, threads=args.threads, device=args.device, precision=precision,
                                  backend=backend, engine_dir=args.engine_dir)
            out[label].warm_up(None)
        except BackendError as err:
            print(f"mmbev onnx: {label} left out: {err}", file=sys.stderr)
    return out


def run(args) -> int:
    import torch
    from mmbev.core.sensors import load_rig
    from mmbev.model import backends
    from mmbev.model.detector import Detector
    try:
        import onnxruntime as ort
    except ImportError as err:
        print(f"mmbev onnx: onnxruntime is not installed ({err}); pip install 'mmbev[onnx]'", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    kinds = ["fusion", "lidar"] if args.model == "all" else [args.model]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"onnxruntime": ort.__version__, "providers": ort.get_available_providers(), "torch": torch.__version__,
              "threads": args.threads, "models": {}}
    lines = [f"# mm-bev ONNX export: onnxruntime {ort.__version__} ({', '.join(ort.get_available_providers())}), "
             f"torch {torch.__version__}, {args.threads} thread(s)", ""]
    rig = load_rig()
    for kind in kinds:
        weights = str(Path(args.weights_dir) / f"{kind}.pt") if args.weights_dir else None
        wid = backends.weights_id(weights, kind)
        folder = backends.engine_folder(args.engine_dir, kind, wid)
        t0 = time.perf_counter()
        eager = Detector(kind, weights, threads=args.threads)
        onnx = Detector(kind, weights, threads=args.threads, backend="onnxruntime", engine_dir=args.engine_dir)
        entry = {"folder": str(folder), "weights": wid, "export_and_load_s": round(time.perf_counter() - t0, 1),
                 "files": {p.name: p.stat().st_size for p in sorted(folder.glob("*.onnx"))}, "max_abs_diff": {}}
        with torch.no_grad():
            for name, (module, x, _, outs, _) in backends.subgraph_specs(eager.model).items():
                want = module(x)
                got = onnx.model.engines[name](x)
                pairs = zip(outs, want) if name == "head" else [(outs[0], want)]
                for k, w in pairs:
                    g = got[k] if name == "head" else got
                    entry["max_abs_diff"][f"{name}.{k}"] = float((g - w).abs().max())
        lines += [f"## {kind}: {folder}", "", "| subgraph output | max abs(onnxruntime - torch) |", "|---|---:|"]
        lines += [f"| {k} | {v:.1e} |" for k, v in entry["max_abs_diff"].items()]
        lines += ["", "files: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in entry["files"].items()), ""]
        if args.bench:
            dets = bench_detectors(kind, weights, args, eager, onnx)
            sample = _inputs(eager)
            calls = {label: _stage_calls(det, sample, rig) for label, det in dets.items()}
            labels = list(dets)
            entry["bench"] = {"device": str(dets[labels[0]].device), "calls": {}}
            lines += [f"Per call on {entry['bench']['device']}, {args.bench} repeats, the variants interleaved call by "
                      f"call, best of two rounds (median / p95 ms; ratio: eager fp32 over each):", "",
                      "| call | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
            for name in calls[labels[0]]:
                rounds = [[_timed(calls[label][name], args.bench) for label in labels] for _ in range(2)]
                best = [{k: min(r[i][k] for r in rounds) for k in rounds[0][i]} for i in range(len(labels))]
                entry["bench"]["calls"][name] = dict(zip(labels, best))
                base = best[0]["median_ms"]
                cells = [f"{b['median_ms']:.1f} / {b['p95_ms']:.1f}"
                         + ("" if i == 0 else f" ({base / max(b['median_ms'], 1e-6):.2f}x)") for i, b in enumerate(best)]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
            lines.append("")
        if args.calibrate:
            entry["calibration"] = calibrate(eager, folder, args.calibrate)
            lines += [f"INT8 calibration tables ({args.calibrate} frames) in {folder / 'trt'}: "
                      + ", ".join(f"{k} {v['tensors']} tensors from {v['samples']} inputs"
                                  for k, v in entry["calibration"].items()), ""]
        if args.trtexec:
            cmds = trtexec_commands(folder)
            entry["trtexec"] = cmds
            lines += ["trtexec builds (on the Jetson, TensorRT's bin folder):", "", "```", *cmds, "```", ""]
        report["models"][kind] = entry
    (out / "onnx-report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "onnx-report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0
