"""A run's results: the RunCollector (detections, the mandatory set, ground truth and the source's end, as `mmbev up`
receives them), the nuScenes results documents (live, and by each keyframe's own frame), the frame and lane
summaries, and the live misses named.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Optional

import numpy as np

from mmbev.core.classes import default_attribute
from mmbev.core.geometry import yaw_to_quat
from mmbev.evaluation.live import publication_of
from mmbev.mesh import decoders
from mmbev.mesh.processes import up_queue
from mmbev.transport.documents import DetectionDocument, meta_flags

log = logging.getLogger("mmbev.up")


def box_to_result(sample_token: str, box) -> dict:
    v = np.nan_to_num(np.asarray(box.velocity, dtype=float))
    speed = float(np.hypot(*v[:2]))
    return {
        "sample_token": sample_token,
        "translation": [float(x) for x in box.center],
        "size": [float(max(x, 1e-3)) for x in box.size_wlh],
        "rotation": [float(x) for x in yaw_to_quat(box.yaw)],
        "velocity": [float(v[0]), float(v[1])],
        "detection_name": box.class_name,
        "detection_score": float(np.clip(box.score, 0.0, 1.0)),
        "attribute_name": default_attribute(box.class_name, speed > 0.5),
    }


class RunCollector:
    """Subscribes to detections (FIFO: every frame counts) and ground truth; writes results and frame records."""

    def __init__(self, session, robot: str):
        from mmbev.transport import topics
        from mmbev.transport.runtime import TopicSubscriber
        self.det_sub = TopicSubscriber(session, topics.topic("detections"), robot, **up_queue("detections"),
                                       decoder=decoders.decode_detections)
        self.mandatory_sub = TopicSubscriber(session, topics.topic("detections/mandatory"), robot,
                                             **up_queue("detections/mandatory"), decoder=decoders.decode_detections)
        self.truth_sub = TopicSubscriber(session, topics.topic("truth"), robot, **up_queue("truth"))
        self.source_sub = TopicSubscriber(session, topics.status_topic("ingest"), robot, **up_queue("status/ingest"),
                                          decoder=decoders.decode_status)
        self.source_end: Optional[dict] = None  # ingest's end-of-source counters, once it has published them
        self.frames: list = []
        self.processed: list = []  # (sensor stamp ns, sample token or "", global boxes) per processed frame
        self.keyframes: list = []  # (sample token, stamp ns) of every keyframe the source published, in order
        self.last_detection_wall = time.monotonic()
        self.mandatory_latency_s: dict = {}
        self.mandatory_arrival_ns: dict = {}  # frame -> wall ns the mandatory set arrived here
        self.mandatory_output_ns: dict = {}  # frame -> wall ns the fusion head published the mandatory set
        self.mandatory_counts: dict = {}
        self.keyframe_wall_ns: dict = {}  # sample token -> the keyframe's exposure instant on the wall clock
        self.full_pubs: list = []  # evaluation.Publication of every full frame (live scoring)
        self.lane_pubs: list = []  # evaluation.Publication of every mandatory-lane output
        self.lane_records: list = []  # one dict per mandatory-lane output: stamps, latency, stages, objects
        self.lane_regions: dict = {}  # lane output stamp -> its pose, decoded region rows, first_seen_ns (misses)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="run-collector", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            det = self.det_sub.recv(timeout=0.2)
            while (m := self.mandatory_sub.poll()) is not None:
                if m.meta.get("lane") == "mandatory":  # the mandatory lane (its own numbering, sensor rate)
                    self._lane_output(m)
                    continue
                # the fusion head's own stamp when it has one (the publish instant), else the arrival here
                lat = m.meta.get("mandatory_latency_s")
                if lat is None:
                    lat = (time.time_ns() - m.meta["exposure_wall_ns"]) * 1e-9
                self.mandatory_latency_s[m.meta.get("frame")] = float(lat)
                self.mandatory_arrival_ns[m.meta.get("frame")] = time.time_ns()
                self.mandatory_output_ns[m.meta.get("frame")] = m.meta.get("output_wall_ns")
                self.mandatory_counts[m.meta.get("frame")] = len(m.boxes)
            while (st := self.source_sub.poll()) is not None:
                counters = st.meta.get("counters", {})
                if counters.get("done"):
                    self.source_end = dict(counters, pid=st.meta.get("pid"))
            while (t := self.truth_sub.poll()) is not None:
                if t.sample_token:
                    self.keyframes.append((t.sample_token, int(t.stamp_ns)))
                    wall = (self.truth_sub.last_header or {}).get("m", {}).get("exposure_wall_ns")
                    self.keyframe_wall_ns[t.sample_token] = int(wall) if isinstance(wall, int) else time.time_ns()
            if det is None:
                continue
            self.last_detection_wall = time.monotonic()
            m = det.meta
            self.frames.append({
                "frame": m.get("frame"), "sensor_stamp_ns": det.stamp_ns, "output_stamp_ns": m.get("output_wall_ns"),
                "exposure_wall_ns": m.get("exposure_wall_ns"), "e2e_latency_s": m.get("e2e_latency_s"),
                "keyframe": bool(m.get("keyframe")), "sample_token": m.get("sample_token", ""),
                "sweeps": m.get("sweeps"), "resolution": m.get("resolution"),
                "lidar_only": bool(m.get("lidar_only")), "camera_age_s": m.get("camera_age_s"),
                "cameras": sorted(m.get("cameras", {})),
                "objects": len(det.boxes), "stage_s": m.get("stage_s", {}),
                "arrival_wall_ns": time.time_ns(),
                "mandatory_latency_s": m.get("mandatory_latency_s"),
                "mandatory_arrival_wall_ns": self.mandatory_arrival_ns.get(m.get("frame")),
                "mandatory_output_wall_ns": self.mandatory_output_ns.get(m.get("frame")),
                "mandatory_objects": self.mandatory_counts.get(m.get("frame")),
                # the coordinator's plan the frame ran under (mmbev.coordinator.coordination.plan_record)
                "plan_id": m.get("plan_id"), "plan_keyframe": bool(m.get("plan_keyframe")),
                "plan_full_frame": bool(m.get("plan_full_frame", True)),
                "lidar_roi_count": m.get("lidar_roi_count", 0), "mandatory_roi_count": m.get("mandatory_roi_count", 0),
                "camera_roi_count": m.get("camera_roi_count", 0), "roi_cameras": m.get("roi_cameras", []),
                "lidar_points": m.get("lidar_points"), "lidar_points_kept": m.get("lidar_points_kept"),
                "camera_pixels_fraction": m.get("camera_pixels_fraction"), "slop_s": m.get("slop_s"),
                "decode_fraction": m.get("decode_fraction"), "coasted": m.get("coasted", 0),
                "coasted_age_max_s": m.get("coasted_age_max_s"), "lidar_cell_fraction": m.get("lidar_cell_fraction"),
                "roi_point_fraction": m.get("roi_point_fraction"),
                "walls": m.get("walls", {}),  # stage -> [arrival, pickup, publish] (mmbev.evaluation.latency)
            })
            self.processed.append((int(det.stamp_ns), m.get("sample_token") or "", list(det.boxes)))
            self.full_pubs.append(publication_of(det, time.time_ns()))

    def _lane_output(self, m) -> None:
        now = time.time_ns()
        meta = m.meta
        self.lane_pubs.append(publication_of(m, time.time_ns()))
        self.lane_regions[int(m.stamp_ns)] = {
            "t": meta.get("t"), "q": meta.get("q"), "rows": list(meta.get("region") or []) + list(meta.get("corridor") or []),
            "first_seen_ns": meta.get("first_seen_ns") if isinstance(meta.get("first_seen_ns"), dict) else {}}
        self.lane_records.append({
            "sensor_stamp_ns": int(m.stamp_ns), "exposure_wall_ns": meta.get("exposure_wall_ns"),
            "output_wall_ns": meta.get("output_wall_ns"), "arrival_wall_ns": now,
            "mandatory_latency_s": meta.get("mandatory_latency_s"), "stage_s": meta.get("stage_s", {}),
            "objects": len(m.boxes), "windows": meta.get("windows"), "decode_fraction": meta.get("decode_fraction"),
            "mandatory_objects_followed": meta.get("mandatory_objects_followed")})

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for s in (self.det_sub, self.mandatory_sub, self.truth_sub, self.source_sub):
            s.close()

    def used_camera(self) -> bool:
        """Whether any full frame of the run fused camera features: False for a LiDAR-only model or profile, or a
        run whose every frame fell back to LiDAR-only (the results' meta.use_camera)."""
        return any(not f["lidar_only"] for f in self.frames)

    def live_results_document(self, max_age_s: float) -> tuple[dict, dict, dict]:
        """The live score's results document (evaluation.publications.live_detections): at each keyframe's exposure instant, the
        newest full frame and mandatory set published by then, moved by v*dt, merged; the same boxes as a
        tracking-results document; the coverage."""
        from mmbev.evaluation.publications import live_detections
        kf = [(tok, stamp, self.keyframe_wall_ns.get(tok, 0)) for tok, stamp in self.keyframes]
        boxes, coverage = live_detections(kf, self.full_pubs, self.lane_pubs, max_age_s)
        return (*results_documents(boxes, self.used_camera()), coverage)

    def results_document(self, carry_max_age_s: float) -> tuple[dict, dict, dict]:
        """The nuScenes results document, one entry per keyframe sample the source published, the same boxes as a
        tracking-results document, and how each was covered (evaluation.keyframe_detections). A keyframe whose own
        frame freshest-wins skipped is scored from what the system knew then: the latest processed frame at most
        carry_max_age_s older, moved by v * dt; with none, an empty list, and the score says so."""
        from mmbev.evaluation.publications import keyframe_detections
        boxes, coverage = keyframe_detections(self.keyframes, self.processed, carry_max_age_s)
        if coverage.own < len(self.keyframes):
            log.info("keyframes: %d processed themselves, %d carried from an earlier frame, %d with nothing",
                     coverage.own, coverage.carried, coverage.none)
        return (*results_documents(boxes, self.used_camera()), coverage.as_dict())


def _results_doc(results: dict, use_camera: bool) -> dict:
    doc = {"meta": meta_flags(use_camera), "results": results}
    DetectionDocument.model_validate(doc)  # the writer checks what every reader checks (transport.documents)
    return doc


def results_documents(boxes: dict, use_camera: bool) -> tuple[dict, dict]:
    """{sample_token: tracked Box3D list (global)} -> (nuScenes detection results, nuScenes tracking results: the
    same boxes with their track ids, evaluation.tracking.tracking_document)."""
    from mmbev.evaluation.tracking import tracking_document, tracking_id_of
    entries = {t: [(box_to_result(t, b), tracking_id_of(b)) for b in bs] for t, bs in boxes.items()}
    detection = _results_doc({t: [e for e, _ in es] for t, es in entries.items()}, use_camera)
    return detection, tracking_document(entries, detection["meta"])


def lane_summary(records: list, duration_s: Optional[float]) -> dict:
    """The mandatory lane's figures: outputs, rate over the scene, latency sensor exposure -> publish."""
    lat = np.array([r["mandatory_latency_s"] for r in records if r.get("mandatory_latency_s") is not None], float)
    if not lat.size:
        return {"lane_frames": 0}
    walls = sorted(r["output_wall_ns"] for r in records if isinstance(r.get("output_wall_ns"), int))
    span = (walls[-1] - walls[0]) * 1e-9 if len(walls) > 1 else 0.0
    gaps = np.diff(walls) * 1e-9 if len(walls) > 1 else np.zeros(0)
    stamps = sorted(int(r["sensor_stamp_ns"]) for r in records if isinstance(r.get("sensor_stamp_ns"), int))
    sensor_span = (stamps[-1] - stamps[0]) * 1e-9 if len(stamps) > 1 else 0.0
    stages: dict = {}
    for r in records:
        for k, v in (r.get("stage_s") or {}).items():
            stages.setdefault(k, []).append(v)
    return {"lane_frames": int(lat.size), "lane_rate_hz": (len(walls) - 1) / span if span > 0 else None,
            # per second of sensor time: the same as lane_rate_hz at real time, what to judge by when the world
            # played slower than real time (a scene rendered as it played)
            "lane_rate_sensor_hz": (len(stamps) - 1) / sensor_span if sensor_span > 0 else None,
            "lane_latency_mean_s": float(lat.mean()), "lane_latency_p50_s": float(np.percentile(lat, 50)),
            "lane_latency_p95_s": float(np.percentile(lat, 95)), "lane_latency_max_s": float(lat.max()),
            "lane_gap_p95_s": float(np.percentile(gaps, 95)) if gaps.size else None,
            "lane_gap_max_s": float(gaps.max()) if gaps.size else None,
            "lane_stage_median_s": {k: float(np.median(v)) for k, v in sorted(stages.items())},
            "lane_stage_p95_s": {k: float(np.percentile(v, 95)) for k, v in sorted(stages.items())}}


def summarize(frames: list, mandatory_latency: Optional[dict] = None) -> dict:
    from mmbev.evaluation.latency import summarize_breakdown
    lat = np.array([f["e2e_latency_s"] for f in frames if f.get("e2e_latency_s") is not None], dtype=float)
    stages: dict = {}
    for f in frames:
        for k, v in (f.get("stage_s") or {}).items():
            stages.setdefault(k, []).append(v)
    out = {
        "frames": len(frames),
        "lidar_only_frames": int(sum(f["lidar_only"] for f in frames)),
        "roi_frames": int(sum(not f.get("plan_full_frame", True) for f in frames)),
        "plan_keyframes": int(sum(bool(f.get("plan_keyframe")) for f in frames)),
        "e2e_mean_s": float(lat.mean()) if lat.size else None,
        "e2e_p50_s": float(np.percentile(lat, 50)) if lat.size else None,
        "e2e_p95_s": float(np.percentile(lat, 95)) if lat.size else None,
        "e2e_max_s": float(lat.max()) if lat.size else None,
        "stage_median_s": {k: float(np.median(v)) for k, v in sorted(stages.items())},
        "stage_p95_s": {k: float(np.percentile(v, 95)) for k, v in sorted(stages.items())},
        "breakdown": summarize_breakdown(frames),
    }
    if mandatory_latency:
        ml = np.array(list(mandatory_latency.values()), dtype=float)
        out["mandatory_mean_s"], out["mandatory_p95_s"] = float(ml.mean()), float(np.percentile(ml, 95))
    return out


def live_misses_of(collector, dataroot: str, cfg) -> Optional[dict]:
    """Every mandatory instance the live run missed, named with its cause (evaluation.misses); None when the
    dataset cannot be read (logged)."""
    from mmbev.evaluation.misses import live_misses
    from mmbev.evaluation.dataset import EvaluationError, load_nuscenes, load_velocity_sidecar
    try:
        nusc = load_nuscenes(dataroot)
        kf = [(tok, stamp, collector.keyframe_wall_ns.get(tok, 0)) for tok, stamp in collector.keyframes]
        return live_misses(nusc, kf, collector.full_pubs, collector.lane_pubs, cfg, collector.lane_regions,
                           load_velocity_sidecar(dataroot))
    except (EvaluationError, OSError, ValueError, KeyError) as err:
        log.warning("naming the live misses failed: %s", err)
        return None
