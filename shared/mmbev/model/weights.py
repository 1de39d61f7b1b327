"""The shipped detector weights: export a training checkpoint to a small model-only file, and load it back.

    python -m mmbev.model.weights --kind fusion --checkpoint out/train-fusion/checkpoint.pt   (writes weights/)
    ... --average-with shared/mmbev/model/weights/fusion.pt   (the mean of the fine-tune and the weights it started from)

A weights file is a plain torch.save dict, loadable with weights_only=True (no pickled code):
    {"format": WEIGHTS_FORMAT, "kind": "fusion" | "lidar", "config": NetworkConfig as a dict (config_to_dict),
     "state_dict": the model's tensors (floating point ones stored as fp16, restored to fp32 on load)}
Training provenance (command, commit, steps, data, time, losses) sits beside it in <kind>.json and in README.md.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Optional

import torch

from mmbev.model.bevfusion import BEVFusion, NetworkConfig

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
WEIGHTS_FORMAT = "mmbev-detector-weights/1"
KINDS = ("fusion", "lidar")
MAX_WEIGHTS_BYTES = 8 * 1024 * 1024  # shipped in the repository: keep each file small


class WeightsError(ValueError):
    """A weights file that is missing or cannot be loaded, with what is wrong."""


def default_weights_path(kind: str) -> Path:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return WEIGHTS_DIR / f"{kind}.pt"


def config_to_dict(cfg: NetworkConfig) -> dict:
    """The network's shape as a weights file records it (plain numbers, the grid as {cell_m, range_m})."""
    return cfg.model_dump()


def config_from_dict(d: dict) -> NetworkConfig:
    """A weights file's recorded shape, checked against config.schema.NetworkConfig."""
    return NetworkConfig.model_validate(d)


def export_weights(checkpoint: Path, kind: str, out_path: Optional[Path] = None, half: bool = True,
                   average_with: Optional[Path] = None) -> Path:
    """A training checkpoint (train.Trainer.save) -> a model-only weights file. Returns the path written.
    average_with: a weights file of the same kind and config (typically the one the fine-tune started from); the
    floating-point tensors written are the mean of the two (a weight-space ensemble, as WiSE-FT: a fine-tune on a
    narrow mix keeps most of its gains there and gives back most of what it lost elsewhere). Integer tensors
    (BatchNorm's batch counts) are the checkpoint's."""

    out_path = Path(out_path) if out_path is not None else default_weights_path(kind)
    state = torch.load(Path(checkpoint), map_location="cpu", weights_only=False)
    cfg = config_from_dict(state["config"])
    if cfg.use_camera != (kind == "fusion"):
        raise WeightsError(f"checkpoint {checkpoint} holds a {'fusion' if cfg.use_camera else 'lidar'} model, "
                           f"not {kind!r}")
    model = dict(state["model"])
    if average_with is not None:
        other, other_cfg = _read_weights(Path(average_with), kind)
        if other_cfg != config_to_dict(cfg):
            raise WeightsError(f"{average_with} holds a model of another configuration than {checkpoint}")
        if set(other) != set(model):
            raise WeightsError(f"{average_with} and {checkpoint} hold different tensors")
        model = {k: ((v.float() + other[k].float()) / 2 if v.is_floating_point() else v) for k, v in model.items()}
    tensors = {k: (v.half() if half and v.is_floating_point() else v).contiguous() for k, v in model.items()}
    doc = {"format": WEIGHTS_FORMAT, "kind": kind, "config": config_to_dict(cfg), "state_dict": tensors}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_suffix(".tmp")
    torch.save(doc, tmp)
    tmp.replace(out_path)
    size = out_path.stat().st_size
    if size > MAX_WEIGHTS_BYTES:
        raise WeightsError(f"{out_path} is {size / 1e6:.1f} MB, over the {MAX_WEIGHTS_BYTES / 1e6:.1f} MB budget")
    return out_path


def load_weights(kind: str, path: Optional[Path] = None, device: str | torch.device = "cpu"
                 ) -> tuple[BEVFusion, NetworkConfig]:
    """The shipped (or given) detector in eval mode, fp32, on device, with its NetworkConfig.
    kind: "fusion" or "lidar". path: default model/weights/<kind>.pt. Raises WeightsError when the file is
    missing, of another format, or of the other kind."""
    path = Path(path) if path is not None else default_weights_path(kind)
    if not path.is_file():
        raise WeightsError(f"no {kind} weights at {path}; train with `mmbev train --model {kind}` and export with "
                           f"`python -m mmbev.model.weights --kind {kind} --checkpoint <checkpoint.pt>`")
    state_dict, config = _read_weights(path, kind)
    cfg = config_from_dict(config)
    model = BEVFusion(cfg)
    model.load_state_dict({k: (v.float() if v.is_floating_point() else v) for k, v in state_dict.items()})
    return model.to(device).eval(), cfg


def _read_weights(path: Path, kind: str) -> tuple[dict, dict]:
    """(state_dict, config dict) of a weights file of `kind`; WeightsError when it is not one."""
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise WeightsError(f"cannot read weights file {path}: {type(e).__name__}: {e}") from e
    if not isinstance(doc, dict) or doc.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"{path} is not an mmbev weights file (format {WEIGHTS_FORMAT})")
    if doc["kind"] != kind:
        raise WeightsError(f"{path} holds {doc['kind']!r} weights, asked for {kind!r}")
    return doc["state_dict"], doc["config"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mmbev.model.weights", description=__doc__.splitlines()[0])
    p.add_argument("--kind", choices=KINDS, required=True)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--out", type=Path, default=None, help="default model/weights/<kind>.pt")
    p.add_argument("--fp32", action="store_true", help="keep fp32 tensors (default: fp16)")
    p.add_argument("--meta", type=Path, default=None, help="a JSON of provenance to write beside as <kind>.json")
    p.add_argument("--average-with", type=Path, default=None, metavar="WEIGHTS",
                   help="write the mean of the checkpoint and this weights file (same kind and config)")
    args = p.parse_args(argv)
    try:
        out = export_weights(args.checkpoint, args.kind, args.out, half=not args.fp32, average_with=args.average_with)
    except WeightsError as err:
        print(f"error: {err}")
        return 2
    if args.meta is not None:
        meta = json.loads(Path(args.meta).read_text())
        out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
