"""The per-service replays: which committed inputs each service gets, frame by frame, and which outputs it is
waited for (tests/replay/test_*.py compare them, tests/replay/regen.py writes them as references).

Inputs (tests/replay/data/):
- sensors.mcap: the calibration and the first N_SWEEPS LiDAR sweeps of a recorded `mmbev up` run (sim:urban seed
  11, lockstep, default config: learned detector) with the camera images, ego states and ground truth of that
  span. Cut down honestly: every POINT_STRIDE-th LiDAR point of each sweep is kept (400x225 images are the live
  sim size, kept whole), so the committed data stays small; the detections are those of the thinned clouds.
- bundles.mcap: what the real sync process made of sensors.mcap (sync mode, pipeline.roi off: full-frame bundles,
  so sync needs no plan from a coordinator that is not there), input of both encoders (the first N_FRAMES).
- features.mcap: the real encoders' outputs on those bundles, input of the fusion head.
- detections.mcap: the real fusion head's outputs on features.mcap, input of the coordinator and (as the newest
  full frame) of the mandatory lane.
Each is regenerated from the one before by regen.py, so the chain is one recorded drive through real processes.
"""
from __future__ import annotations

import time

from harness import DATA, ServiceReplay, header_meta, read_mcap
from mmbev.core.sensors import CAMERAS
from mmbev.transport import messages

N_SWEEPS = 3
POINT_STRIDE = 16
N_FRAMES = 2  # bundles -> encoders -> fusion head -> coordinator: the first two frames (the BEV features
# are 1 MiB a frame each, fp16)
LIDAR = "sensor/lidar/LIDAR_TOP"
CAMS = tuple(f"sensor/camera/{c}" for c in CAMERAS)
SLOP_NS = 90_000_000  # pipeline.slop_s of the default config: sync takes images up to this far after a sweep
FULL_FRAME = {"MMBEV_PIPELINE__ROI": "false"}  # sync: full-frame bundles (no plan to wait for)
SERVICES = ("ingest", "sync", "camera_encoder", "lidar_encoder", "fusion_head", "coordinator", "mandatory_lane")


def stamp(header: bytes) -> int:
    return messages.decode_header(header)["s"]


def load(name: str) -> list:
    return read_mcap(DATA / name)


def calibration(sensors: list) -> tuple:
    return next((h, p) for t, h, p in sensors if t == "calibration")


def frames_of(outputs: list, name: str) -> list:
    return [o[name] for o in outputs]


# ------------------------------------------------------------------------------------------------ services
def run_sync(sensors: list) -> list:
    """Per sweep: the images up to its slop window not sent yet, then the sweep; its bundle; then the detections
    sync (sync mode) waits for before the next frame (an empty set under that frame's record: sync reads only its
    frame id, but its decoder checks the record)."""
    sweeps = [(h, p) for t, h, p in sensors if t == LIDAR]
    cams = sorted(((stamp(h), t, h, p) for t, h, p in sensors if t in CAMS), key=lambda c: (c[0], c[1]))
    outputs, sent = [], 0
    with ServiceReplay("sync", [LIDAR, *CAMS, "detections"], ["bundle"], calibration(sensors), FULL_FRAME,
                       extra_args=("--mode", "sync")) as svc:
        for k, (h, p) in enumerate(sweeps):
            while sent < len(cams) and cams[sent][0] <= stamp(h) + SLOP_NS:
                svc.send(cams[sent][1], cams[sent][2], cams[sent][3])
                sent += 1
            time.sleep(0.3)  # the images are in sync's FIFOs before the sweep that bundles them
            svc.send(LIDAR, h, p)
            bundle = svc.wait("bundle", k)
            outputs.append({"bundle": bundle})
            # the fusion head's answer: no boxes, the frame record it copies from the bundle (all sync reads of it)
            svc.pubs["detections"].put_encoded(messages.encode_detections(messages.Detections(
                stamp(h), [], meta=header_meta(bundle.header))))
    return outputs


def run_encoder(service: str, bundles: list, sensors: list) -> list:
    out_topic = "feature/camera" if service == "camera_encoder" else "feature/lidar"
    outputs = []
    with ServiceReplay(service, ["bundle"], [out_topic], calibration(sensors), extra_args=("--mode", "sync")) as svc:
        for k, (_, h, p) in enumerate(bundles[:N_FRAMES]):
            svc.send("bundle", h, p)
            outputs.append({out_topic: svc.wait(out_topic, header_meta(h)["frame"])})
    return outputs


def run_fusion(features: list, sensors: list) -> list:
    by_frame: dict = {}
    for t, h, p in features:
        by_frame.setdefault(header_meta(h)["frame"], {})[t] = (h, p)
    outputs = []
    with ServiceReplay("fusion_head", ["feature/camera", "feature/lidar"], ["detections"], calibration(sensors),
                       extra_args=("--mode", "sync")) as svc:
        for frame in sorted(by_frame):
            f = by_frame[frame]
            svc.send("feature/camera", *f["feature/camera"])  # first: the head matches it to the LiDAR frame
            svc.send("feature/lidar", *f["feature/lidar"])
            outputs.append({"detections": svc.wait("detections", frame)})
    return outputs


def run_coordinator(detections: list, sensors: list) -> list:
    """Per frame: the ego states and ground truth up to its stamp, then its detections; its criticality and plan."""
    side = sorted(((stamp(h), t, h, p) for t, h, p in sensors if t in ("sensor/ego", "truth")), key=lambda s: s[0])
    outputs, sent = [], 0
    with ServiceReplay("coordinator", ["sensor/ego", "truth", "detections"], ["criticality", "plan"],
                       calibration(sensors)) as svc:
        for _, h, p in detections:
            while sent < len(side) and side[sent][0] <= stamp(h):
                svc.send(side[sent][1], side[sent][2], side[sent][3])
                sent += 1
            frame = header_meta(h)["frame"]
            time.sleep(0.3)  # the ego states (an express topic of their own) are in before the detections
            svc.send("detections", h, p)
            outputs.append({"criticality": svc.wait("criticality", frame), "plan": svc.wait("plan")})
    return outputs


def run_lane(sensors: list, detections: list) -> list:
    """Every other sweep (the lane's 10 Hz gate passes sweeps >= 90 ms apart): the ego states up to it and the
    newest full frame before it, then the sweep; its mandatory set."""
    sweeps = [(h, p) for t, h, p in sensors if t == LIDAR][::2]
    egos = sorted(((stamp(h), h, p) for t, h, p in sensors if t == "sensor/ego"), key=lambda e: e[0])
    full = [(stamp(h), h, p) for _, h, p in detections]
    outputs, sent = [], 0
    with ServiceReplay("mandatory_lane", [LIDAR, "sensor/ego", "detections"], ["detections/mandatory"],
                       calibration(sensors)) as svc:
        for h, p in sweeps:
            while sent < len(egos) and egos[sent][0] <= stamp(h):
                svc.send("sensor/ego", egos[sent][1], egos[sent][2])
                sent += 1
            before = [f for f in full if f[0] < stamp(h)]
            if before:
                svc.send("detections", before[-1][1], before[-1][2])
            time.sleep(0.3)  # the ego and the full frame are polled when the sweep is taken
            svc.send(LIDAR, h, p)
            outputs.append({"detections/mandatory": svc.wait("detections/mandatory", stamp=stamp(h))})
    return outputs
