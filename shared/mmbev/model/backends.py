"""Where and how the detector computes: the device (CPU, CUDA), the precision, and the backend that runs its dense
subgraphs (eager PyTorch, ONNX Runtime, TensorRT through ONNX Runtime's TensorRT execution provider).

The model (bevfusion.BEVFusion) is five dense subgraphs with the sparse glue between them:

    name        input                                 output                         exported dims that vary
    camera      images (M, 3, H, W) float, -0.5..0.5  features (M, D + C, H/s, W/s)   M cameras, H, W (crops)
    pfn         points (P, 10) decorated points       features (P, C_lidar)           P points
    lidar_bev   pillars (1, C_lidar, X, Y)            features (1, C_lidar, X, Y)     X, Y (the lane's spans)
    bev         maps (1, C_cam + C_lidar, X, Y)       features (1, 2 C_bev, X, Y)     X, Y (decode windows)
    head        features (1, 2 C_bev, X, Y)           heatmap, offset, z, size, rot, vel (1, c, X, Y)

What stays outside them, in PyTorch on the same device: voxelization (torch.unique over the points' cells) and
the pillars' scatter-max, the lift-splat geometry and its sum-pool (index_add_), the crops, pastes and windows.
Those are gathers and scatters with data-dependent sizes (torch.unique exports to ONNX's Unique, which TensorRT
does not build), and the pools are what CUDA-BEVFusion and CUDA-PointPillars write as their own CUDA kernels (bevpool,
voxelization) rather than export.

Every subgraph keeps its dynamic dims, so one export serves the dense pass, the ROI crops at any shared shape,
the half-resolution crops, the lane's spans and the sparse decode's windows. TensorRT needs a shape range for
each (trt_profiles(), used for the engine cache and printed by `mmbev onnx --trtexec`).

Pure core: no Zenoh, no FastAPI. onnx / onnxruntime are imported only when asked for.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
from torch import nn

SUBGRAPHS = ("camera", "pfn", "lidar_bev", "bev", "head")
BACKENDS = ("torch", "onnxruntime", "tensorrt")
OPSET = 17
MANIFEST = "manifest.json"
HEAD_KEYS = ("heatmap", "offset", "z", "size", "rot", "vel")


class BackendError(RuntimeError):
    """The asked device, precision or backend cannot run here; the message says why and what would."""


# ----------------------------------------------------------------------------------------------------- device
def resolve_device(spec: str = "auto") -> torch.device:
    """'auto' -> the first CUDA device when torch sees one, else the CPU; 'cpu'; 'cuda' or 'cuda:N' (checked)."""
    spec = (spec or "auto").strip().lower()
    if spec == "auto":
        return torch.device("cuda:0") if torch.cuda.is_available() else torch.device("cpu")
    if spec == "cpu":
        return torch.device("cpu")
    m = re.fullmatch(r"cuda(?::(\d+))?", spec)
    if not m:
        raise BackendError(f"detector.device {spec!r}: use auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise BackendError(f"detector.device {spec!r}: this torch ({torch.__version__}) sees no CUDA device "
                           f"(torch.version.cuda={torch.version.cuda}); use auto or cpu")
    index = int(m.group(1) or 0)
    if index >= torch.cuda.device_count():
        raise BackendError(f"detector.device {spec!r}: only {torch.cuda.device_count()} CUDA device(s) here")
    return torch.device(f"cuda:{index}")


def resolve_precision(precision: str, device: torch.device, backend: str = "torch") -> str:
    """'auto' -> fp16 on CUDA, fp32 on the CPU; fp16 on the CPU is allowed (slow: for checking its accuracy);
    int8 only where TensorRT builds the engines from a calibration table."""
    precision = precision or "auto"
    if precision == "auto":
        return "fp16" if device.type == "cuda" else "fp32"
    if precision == "int8" and backend != "tensorrt":
        raise BackendError("detector.precision int8 needs detector.backend tensorrt (engines built from the "
                           "calibration table of `mmbev onnx --calibrate`)")
    if precision not in ("fp32", "fp16", "int8"):
        raise BackendError(f"detector.precision {precision!r}: use auto, fp32, fp16 or int8")
    return precision


def autocast(device: torch.device, precision: str):
    """The context the torch backend computes in: fp16 autocast for precision fp16 (convs and matmuls in half,
    reductions and the pools in fp32), nothing for fp32."""
    if precision != "fp16":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.float16)


def emulate_fp16(model: nn.Module) -> nn.Module:
    """fp16 autocast's numerics at fp32 speed on a CPU (where real half convolutions ran ~200x slower), for checking
    accuracy: every convolution's and linear layer's weights, inputs and outputs are rounded to fp16 (an input
    beyond fp16's range becomes inf, as it would), and they accumulate in fp32 as tensor cores do. What autocast
    also runs in half and this leaves in fp32: the elementwise adds and ReLUs between them (each one more fp16
    rounding on the GPU). The lift-splat and the pools are fp32 under autocast too. In place; returns the model."""
    def rounded(x):
        return x.half().float() if torch.is_tensor(x) and x.is_floating_point() else x

    for m in model.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            with torch.no_grad():
                m.weight.copy_(rounded(m.weight))
                if m.bias is not None:
                    m.bias.copy_(rounded(m.bias))
            m.register_forward_pre_hook(lambda _m, args: tuple(rounded(a) for a in args))
            m.register_forward_hook(lambda _m, _args, out: rounded(out))
    return model


def share_gpu(device: torch.device, memory_fraction: float) -> None:
    """Several mesh processes on one GPU: each is its own CUDA context (~300-500 MB each); memory_fraction > 0 caps
    this process's caching allocator so one stage cannot starve the others (torch's per-process fraction)."""
    if device.type == "cuda" and memory_fraction > 0:
        torch.cuda.set_per_process_memory_fraction(float(memory_fraction), device)


class HostBuffers:
    """Arrays crossing Zenoh -> the device. On CUDA, through pinned (page-locked) host buffers kept per name and
    grown by doubling, so a frame allocates no host memory and the copy is asynchronous; on the CPU, the numpy
    array as a tensor without a copy."""

    def __init__(self, device: torch.device):
        self.device = device
        self._pinned: dict[str, torch.Tensor] = {}

    def tensor(self, name: str, array: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(array))
        if self.device.type != "cuda":
            return t
        buf = self._pinned.get(name)
        if buf is None or buf.dtype != t.dtype or buf.numel() < t.numel():
            buf = torch.empty(max(t.numel(), 2 * (buf.numel() if buf is not None else 0), 1), dtype=t.dtype,
                              pin_memory=True)
            self._pinned[name] = buf
        staged = buf[:t.numel()].view(t.shape)
        staged.copy_(t)
        return staged.to(self.device, non_blocking=True)


# --------------------------------------------------------------------------------------------------- subgraphs
class _Head(nn.Module):
    """The head as a tuple in HEAD_KEYS order (ONNX outputs are positional)."""

    def __init__(self, head):
        super().__init__()
        self.head = head

    def forward(self, x):
        out = self.head(x)
        return tuple(out[k] for k in HEAD_KEYS)


class _Fn(nn.Module):
    def __init__(self, fn: Callable, owner: nn.Module):
        super().__init__()
        self.owner = owner
        self.fn = fn

    def forward(self, x):
        return self.fn(x)


def subgraph_specs(model) -> dict:
    """name -> (module, example input, input name, output names, dynamic axes) for the model's dense subgraphs."""
    cfg = model.cfg
    n = cfg.grid.size
    specs = {}
    if cfg.use_camera:
        x = torch.rand(2, 3, cfg.image_height, cfg.image_width) - 0.5
        specs["camera"] = (_Fn(model.camera_net, model), x, "images", ["features"],
                           {"images": {0: "cameras", 2: "height", 3: "width"},
                            "features": {0: "cameras", 2: "feature_height", 3: "feature_width"}})
    specs["pfn"] = (model.pillars.pfn, torch.randn(1000, 10), "points", ["features"],
                    {"points": {0: "points"}, "features": {0: "points"}})
    specs["lidar_bev"] = (model.lidar_bev, torch.randn(1, cfg.lidar_channels, n, n), "pillars", ["features"],
                          {"pillars": {2: "x", 3: "y"}, "features": {2: "x", 3: "y"}})
    c_in = cfg.lidar_channels + (cfg.camera_bev_channels if cfg.use_camera else 0)
    specs["bev"] = (_Fn(model.bev_net, model), torch.randn(1, c_in, n, n), "maps", ["features"],
                    {"maps": {2: "x", 3: "y"}, "features": {2: "x", 3: "y"}})
    specs["head"] = (_Head(model.head), torch.randn(1, model.bev_backbone.out_channels, n, n), "features",
                     list(HEAD_KEYS), {"features": {2: "x", 3: "y"}, **{k: {2: "x", 3: "y"} for k in HEAD_KEYS}})
    return specs


def trt_profiles(model) -> dict:
    """TensorRT shape ranges (min, opt, max) per subgraph input, for trtexec --minShapes/--optShapes/--maxShapes."""
    cfg = model.cfg
    n = cfg.grid.size
    unit = 2 * cfg.feature_stride
    c_in = cfg.lidar_channels + (cfg.camera_bev_channels if cfg.use_camera else 0)
    prof = {
        "pfn": ("points", (1, 10), (40000, 10), (400000, 10)),
        "lidar_bev": ("pillars", (1, cfg.lidar_channels, 2, 2), (1, cfg.lidar_channels, n, n),
                      (1, cfg.lidar_channels, n, n)),
        "bev": ("maps", (1, c_in, 2, 2), (1, c_in, n, n), (1, c_in, n, n)),
        "head": ("features", (1, 2 * cfg.bev_channels, 2, 2), (1, 2 * cfg.bev_channels, n, n),
                 (1, 2 * cfg.bev_channels, n, n)),
    }
    if cfg.use_camera:
        prof["camera"] = ("images", (1, 3, unit, unit), (6, 3, cfg.image_height, cfg.image_width),
                          (6, 3, cfg.image_height, cfg.image_width))
    return prof


def weights_id(path: Optional[Path], kind: str) -> str:
    from mmbev.model.weights import default_weights_path
    path = Path(path) if path else default_weights_path(kind)
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def export(model, out_dir: Path, kind: str, wid: str, opset: int = OPSET) -> dict:
    """Write every subgraph of `model` (eval, BN folded, fp32, CPU) as OUT/<name>.onnx with MANIFEST; returns the
    manifest. Written to a temporary folder first and moved in whole, so processes exporting at the same time
    (the encoders and the fusion head all load the fusion model) leave one complete folder."""
    out_dir = Path(out_dir)
    if (out_dir / MANIFEST).is_file():
        return json.loads((out_dir / MANIFEST).read_text())
    import warnings
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    manifest = {"format": "mmbev-onnx/1", "kind": kind, "weights": wid, "opset": opset, "torch": torch.__version__,
                "subgraphs": {}, "trt_profiles": {}}
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for name, (module, x, in_name, out_names, axes) in subgraph_specs(model).items():
                torch.onnx.export(module.eval(), (x,), str(tmp / f"{name}.onnx"), input_names=[in_name],
                                  output_names=out_names, dynamic_axes=axes, opset_version=opset, dynamo=False)
                manifest["subgraphs"][name] = {"file": f"{name}.onnx", "input": in_name, "outputs": out_names}
        manifest["trt_profiles"] = {k: {"input": v[0], "min": v[1], "opt": v[2], "max": v[3]}
                                    for k, v in trt_profiles(model).items()}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        try:
            tmp.rename(out_dir)
        except OSError:  # another process got there first: theirs is as good
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return json.loads((out_dir / MANIFEST).read_text())


def engine_folder(engine_dir: str, kind: str, wid: str) -> Path:
    root = Path(engine_dir or os.environ.get("MMBEV_ENGINE_DIR", ".cache/mmbev/engines"))
    return root / f"{kind}-{wid}-opset{OPSET}"


# ------------------------------------------------------------------------------------------------- ORT engines
class OrtEngine:
    """One subgraph's ONNX Runtime session as a callable on torch tensors. On the CPU the tensors cross as numpy
    without copies; on CUDA the inputs and outputs stay on the device (I/O binding on the tensors' memory)."""

    def __init__(self, session, in_name: str, out_names: list, device: torch.device, as_dict: bool):
        self.session, self.in_name, self.out_names = session, in_name, list(out_names)
        self.device, self.as_dict = device, as_dict

    def __call__(self, x: torch.Tensor):
        x = x.float().contiguous()
        if self.device.type == "cuda":
            binding = self.session.io_binding()
            binding.bind_input(self.in_name, "cuda", self.device.index or 0, np.float32, tuple(x.shape),
                               x.data_ptr())
            for name in self.out_names:
                binding.bind_output(name, "cuda", self.device.index or 0)
            self.session.run_with_iobinding(binding)
            outs = [torch.from_dlpack(v) for v in binding.get_outputs()]  # OrtValue speaks __dlpack__
        else:
            outs = [torch.from_numpy(o) for o in self.session.run(self.out_names, {self.in_name: x.numpy()})]
        if self.as_dict:
            return dict(zip(self.out_names, outs))
        return outs[0]


def providers(backend: str, device: torch.device, precision: str, folder: Path, profiles: dict, name: str) -> list:
    """ONNX Runtime execution providers for a backend on a device (first choice first; CPU last)."""
    dev = {"device_id": device.index or 0}
    if backend == "onnxruntime":
        return ([("CUDAExecutionProvider", dev)] if device.type == "cuda" else []) + ["CPUExecutionProvider"]
    # tensorrt: engines built by TensorRT from the ONNX file on first use, cached under folder/trt
    p = profiles.get(name)
    shapes = (lambda k: f"{p['input']}:{'x'.join(str(v) for v in p[k])}") if p else None
    trt = {**dev, "trt_engine_cache_enable": True, "trt_engine_cache_path": str(folder / "trt"),
           "trt_fp16_enable": precision in ("fp16", "int8"), "trt_int8_enable": precision == "int8"}
    if precision == "int8":  # one table per subgraph: tensor names repeat across them ("features")
        trt["trt_int8_calibration_table_name"] = f"calibration-{name}.flatbuffers"
    if shapes:
        trt.update(trt_profile_min_shapes=shapes("min"), trt_profile_opt_shapes=shapes("opt"),
                   trt_profile_max_shapes=shapes("max"))
    return [("TensorrtExecutionProvider", trt), ("CUDAExecutionProvider", dev), "CPUExecutionProvider"]


def attach(model, backend: str, device: torch.device, precision: str, folder: Path, kind: str, wid: str,
           threads: int = 1) -> dict:
    """Export the model's subgraphs to `folder` (once; reused after) and install ONNX Runtime sessions of them as
    model.engines. Raises BackendError with the reason when the backend cannot run here (onnxruntime missing, no
    CUDA / TensorRT provider in this onnxruntime build). Returns what was attached (for the service's log)."""
    if backend == "torch":
        model.engines.clear()
        return {"backend": "torch"}
    try:
        import onnxruntime as ort
    except ImportError as err:
        raise BackendError(f"detector.backend {backend}: onnxruntime is not installed ({err}); "
                           f"pip install 'mmbev[onnx]' (onnxruntime-gpu on a CUDA machine, JetPack's on a Jetson)")
    available = ort.get_available_providers()
    want = {"onnxruntime": "CUDAExecutionProvider" if device.type == "cuda" else "CPUExecutionProvider",
            "tensorrt": "TensorrtExecutionProvider"}[backend]
    if want not in available:
        raise BackendError(f"detector.backend {backend} on {device}: this onnxruntime ({ort.__version__}) has no "
                           f"{want} (it has {', '.join(available)})")
    manifest = export(model, folder, kind, wid)
    missing = [n for n in manifest["subgraphs"] if not (folder / "trt" / f"calibration-{n}.flatbuffers").is_file()]
    if precision == "int8" and missing:
        raise BackendError(f"detector.precision int8: no calibration table for {', '.join(missing)} in "
                           f"{folder / 'trt'}; write them with `mmbev onnx --model {kind} --calibrate 24`")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    engines = {}
    for name, sub in manifest["subgraphs"].items():
        sess = ort.InferenceSession(str(folder / sub["file"]), opts,
                                    providers=providers(backend, device, precision, folder,
                                                        manifest.get("trt_profiles", {}), name))
        if sess.get_providers()[0] != want:
            raise BackendError(f"detector.backend {backend}: onnxruntime fell back to {sess.get_providers()[0]} "
                               f"for the {name} subgraph")
        engines[name] = OrtEngine(sess, sub["input"], sub["outputs"], device, as_dict=name == "head")
    model.engines.clear()
    model.engines.update(engines)
    return {"backend": backend, "provider": want, "folder": str(folder), "subgraphs": sorted(engines)}
