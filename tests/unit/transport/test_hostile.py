"""Hostile inputs at volume, pure level: >= 1000 generated payloads at every input topic (tests/hostile_payloads.py:
garbage bytes, truncated headers and payloads, wrong types, shapes and dtypes, sizes off, NaN/inf and huge values,
huge declared sizes, deep nesting, broken metadata), through the decoder its subscribers use (mmbev.mesh.decoders)
and the subscriber's own counting (TopicSubscriber._decode). Each payload is either rejected with a DecodeError of
a known reason — counted per reason, logged once per reason — or accepted, and then the stage code that reads the
topic runs on it without raising. Plus: declared sizes are checked against the bytes present before anything is
allocated (tracemalloc, and a hard address-space limit in a subprocess)."""
from __future__ import annotations

import collections
import functools
import logging
import subprocess
import sys
import textwrap
import time
import tracemalloc

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hostile_payloads as hp
from mmbev.mesh import decoders
from mmbev.transport import messages as m
from mmbev.transport import runtime, topics

EXAMPLES = 1000
VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 64 - 1) | st.floats() | st.text(max_size=6)
    | st.binary(max_size=6), lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=4), c, max_size=3),
    max_leaves=8)


def decoder_of(name):
    return decoders.decoder(name) or m.CODECS[topics.topic(name).payload].decode


def counting_subscriber(name):
    """A TopicSubscriber without a session: its real _decode / _count_error on the topic's decoder."""
    sub = object.__new__(runtime.TopicSubscriber)
    sub.topic, sub.key = topics.topic(name), topics.key(name)
    sub._decode_fn = decoder_of(name)
    sub.decode_errors, sub.last_header, sub.valid = collections.Counter(), None, True
    sub._popped_wall = sub.last_arrival_wall_ns = None
    return sub


# ----------------------------------------------------------------------------------- what reads each topic
class Consumers:
    """The stage code that reads each topic, run on every accepted payload (must not raise)."""

    def __init__(self):
        from mmbev.config.live import LiveConfig
        from mmbev.coordinator.step import CoordinatorStage
        from mmbev.evaluation.live import LiveScorer
        from mmbev.mesh.counters import FrameCounter
        from mmbev.stages.camera.step import CameraEncoder
        from mmbev.stages.fusion.step import FusionHead
        from mmbev.stages.lidar.step import LidarEncoder
        from mmbev.stages.sync.step import SyncStage
        self.cfg, self.rig = hp.cfg(), hp.rig()
        self.counter = FrameCounter("hostile")
        self.live = LiveConfig(self.cfg, service="hostile")
        self.coordinator = CoordinatorStage(self.cfg, self.counter)
        self.coordinator.set_rig(self.cfg, self.rig)
        self.scorer = LiveScorer(self.cfg)
        self.lidar_encoder = LidarEncoder(self.rig, None, self.counter)
        self.camera_encoder = CameraEncoder(self.cfg, self.rig, None, self.counter)
        self.fusion = FusionHead(self.cfg, self.rig, None, self.counter)
        self.sync = SyncStage(self.rig, {}, self.counter)
        self.valid = {name: decoder_of(name)(*hp.samples(name)[0]) for name in
                      ("sensor/lidar/LIDAR_TOP", "sensor/ego", "detections", "feature/lidar")}
        self.stamp = hp.T0

    def __call__(self, name: str, obj) -> None:
        if name.startswith("sensor/"):
            self._sensor(name, obj)
        elif name.startswith("status/"):
            self._status(name, obj)
        else:
            getattr(self, "_" + name.replace("/", "_"))(name, obj)

    def _walls(self):
        now = time.time_ns()
        return [now, now, 0]

    def _sweep(self, sweep):
        from dataclasses import replace
        from mmbev.stages.lane.mandatory import sweep_points_ego
        from mmbev.stages.sync.bundle import compensate_sweeps
        sweep_points_ego(sweep.points, self.rig["LIDAR_TOP"].sensor_to_ego)
        self.stamp += 50_000_000
        compensate_sweeps([self.valid["sensor/lidar/LIDAR_TOP"], replace(sweep, stamp_ns=self.stamp)],
                          self.rig["LIDAR_TOP"])
        use_plan = self.sync.push(replace(sweep, stamp_ns=self.stamp))
        if use_plan is not None:
            self.sync.bundle(sweep, {}, True, use_plan, self.cfg.pipeline, self._walls(), time.time_ns())

    def _plan(self, name, msg):
        from mmbev.coordinator.coordination import (camera_crops, lidar_keep_mask, mandatory_mask, plan_for_bundle,
                                                    plan_record, plan_windows, pose_matrix)
        from mmbev.core.geometry import BevGrid
        plan = msg.meta
        self.sync.offer_plan(plan)
        self._sweep(self.valid["sensor/lidar/LIDAR_TOP"])
        bundle_plan = plan_for_bundle(plan, pose_matrix([1.0, 2.0, 0.0], [1.0, 0, 0, 0]))
        for p in (plan, bundle_plan):
            lidar_keep_mask(np.zeros((10, 3)), p, np.random.default_rng(0))
            mandatory_mask(self.valid["detections"].boxes, p, self.cfg.criticality)
            plan_record(p)
            plan_windows(p, BevGrid(0.8, 51.2), 4)
            try:
                camera_crops(p, self.rig, list(self.rig.cameras), (256, 704), 16)
            except (ValueError, TypeError, KeyError):  # the camera encoder's own guard: counted, dense pass
                pass

    def _sensor(self, name, obj):
        if name.startswith("sensor/lidar/"):
            self._sweep(obj)
        elif name == "sensor/ego":
            self.coordinator.egos.clear()  # alone in the history: the frame below is judged with it, whatever its stamp
            self.coordinator._stamps.clear()
            self.coordinator.add_egos([obj])
            self.scorer.add_ego(obj)
            self.coordinator.step(self.valid["detections"], self.cfg, 1)
        else:  # a camera frame: sync buffers it and may bundle it
            self.sync.intake.buffer.push(obj)

    def _truth(self, name, truth):
        from mmbev.evaluation.live import score_frame
        ego = self.valid["sensor/ego"]
        score_frame(truth.boxes, self.valid["detections"].boxes, ego.pose.translation, ego.pose.rotation,
                    ego.velocity, ego.speed, self.cfg)
        self.scorer.add_truth(truth, time.time_ns())
        self.scorer.due(time.time_ns() + 10 ** 9)

    def _bundle(self, name, b):
        from mmbev.stages.camera.step import bundle_images
        self.lidar_encoder.encode(b, self.cfg, self._walls())
        bundle_images(b, 4, self.counter)
        self.camera_encoder.encode(b, self.cfg, self._walls())

    def _feature_lidar(self, name, lf):
        self.fusion.fuse(lf, self.cfg, 0.0, self._walls())

    def _feature_camera(self, name, cf):
        from dataclasses import replace
        self.fusion.cameras.add(cf)
        lf = self.valid["feature/lidar"]
        self.fusion.fuse(replace(lf, meta={**lf.meta, "frame": cf.meta["frame"]}), self.cfg, 0.0, self._walls())

    def _detections(self, name, det):
        from mmbev.evaluation.live import publication_of
        self.coordinator.step(det, self.cfg, 1)
        self.scorer.feed(time.time_ns(), det, [], [], [])
        publication_of(det, time.time_ns())

    def _detections_mandatory(self, name, det):
        self.scorer.feed(time.time_ns(), None, [det], [], [])

    def _criticality(self, name, msg):
        from mmbev.control.problems import jsonable
        jsonable(msg.meta)

    def _config(self, name, msg):
        from mmbev.config.store import restore_config
        restore_config(self.cfg, msg.meta)
        self.live.offer(msg.meta)

    def _config_update(self, name, msg):
        self.live.offer(msg.meta)

    def _calibration(self, name, msg):
        from mmbev.core.sensors import rig_from_dict
        rig_from_dict(msg.meta["rig"])["LIDAR_TOP"].sensor_to_ego

    def _status(self, name, msg):
        from mmbev.mesh.supervisor import StallWatch
        from mmbev.control.problems import jsonable
        meta = msg.meta
        primary = (meta.get("inputs") or {}).get("bundle")
        StallWatch().observe("sync", meta.get("counters") or {}, int((primary or {}).get("received") or 0), 1.0)
        jsonable(meta)


@pytest.fixture(scope="module")
def consumers():
    return Consumers()


# ----------------------------------------------------------------------------------------------- the fuzz
def test_every_input_topic_has_a_valid_sample_its_decoder_accepts():
    for name in hp.INPUT_TOPICS:
        for header, payload in hp.samples(name):
            decoder_of(name)(header, payload)
    subscribed = {s.topic for s in topics.SUBSCRIPTIONS}
    for pattern in subscribed:
        assert any(topics._topic_matches(pattern, t) for t in hp.INPUT_TOPICS), pattern


@pytest.mark.parametrize("name", hp.INPUT_TOPICS)
def test_hostile_payloads_are_rejected_with_a_reason_or_safe_to_use(name, consumers, caplog):
    """>= 1000 per topic: hypothesis picks each payload's seed and mutations (cheap draws, so the volume costs
    little); the mutation engine builds it from a valid message of the topic."""
    sub = counting_subscriber(name)
    outcomes = collections.Counter()

    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(seed=st.integers(0, 2 ** 32 - 1), kinds=st.lists(st.sampled_from(hp.KINDS), min_size=1, max_size=3))
    def run(seed, kinds):
        outcomes["sent"] += 1
        feed(sub, consumers, name, *hp.mutate(np.random.default_rng(seed), name, kinds=kinds), outcomes)

    with caplog.at_level(logging.WARNING, logger="mmbev.transport"):
        run()
    rejected = sum(sub.decode_errors.values())
    assert outcomes["sent"] >= EXAMPLES
    assert rejected + outcomes["accepted"] == outcomes["sent"]  # every payload counted
    assert set(sub.decode_errors) <= set(m.REASONS)
    # logged once per kind of error, not once per message
    dropped = [r for r in caplog.records if "dropped a message" in r.getMessage()]
    assert len(dropped) == len(sub.decode_errors)
    assert rejected > 0, "the mutations never produced a payload the decoder refuses: the fuzz tests nothing"
    # the issue note's table row (pytest -s shows it): topic | sent | rejected | accepted | crashes | reasons
    print(f"\n{name} | {outcomes['sent']} | {rejected} | {outcomes['accepted']} | 0 | {dict(sub.decode_errors)}")


def feed(sub, consumers, name, header, payload, outcomes):
    before = sum(sub.decode_errors.values())
    decoded = sub._decode((header, payload))  # DecodeError -> counted, None; any other exception fails the test
    if decoded is None:
        assert sum(sub.decode_errors.values()) == before + 1
        return
    outcomes["accepted"] += 1
    consumers(name, decoded)


@settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(name=st.sampled_from(hp.INPUT_TOPICS), seed=st.integers(0, 2 ** 32 - 1),
       kinds=st.lists(st.sampled_from(("header_field", "meta", "nested", "layout_entry", "layout_shape")),
                      min_size=1, max_size=2), value=VALUES)
def test_hypothesis_built_values_in_every_field(name, seed, kinds, value):
    """The structure side: hypothesis builds the hostile value itself (any msgpack-able tree) and puts it in a
    header field, a metadata field, a nested field (the plan, stage timings) or an array layout."""
    sub = counting_subscriber(name)
    feed(sub, CONSUMERS(), name, *hp.mutate(np.random.default_rng(seed), name, value, kinds),
         collections.Counter())


@functools.lru_cache(maxsize=None)
def CONSUMERS():  # noqa: N802 -- one instance for the hypothesis test (fixtures do not mix with @given)
    return Consumers()


@pytest.mark.parametrize("name", [t for _, t in __import__("mmbev.stages.sync.step", fromlist=["Pacer"]).Pacer.TOPICS])
def test_the_pacers_header_only_reads_are_safe(name):
    """sync's pacer reads only the headers of feature/lidar, feature/camera and detections (their frame ids):
    decoders.decode_frame_header, then Pacer._drain on whatever it accepts."""
    from mmbev.stages.sync.step import Pacer
    sub = counting_subscriber(name)
    sub._decode_fn = decoders.decode_frame_header
    got = []
    stub = type("Sub", (), {"poll": staticmethod(lambda: got.pop() if got else None)})()
    idle = type("Sub", (), {"poll": staticmethod(lambda: None)})()
    pacer = Pacer({k: stub if t == name else idle for k, t in Pacer.TOPICS})
    rng = np.random.default_rng(11)
    for _ in range(EXAMPLES):
        header = sub._decode(hp.mutate(rng, name))
        if header is not None:
            got.append(header)
            pacer._drain()
            pacer.sent(3, camera_planned=False)
            pacer.ready(0.0)
    assert sum(sub.decode_errors.values()) > EXAMPLES // 2


def test_malformed_frames_are_rejected_with_the_reason_that_fits():
    """A few hand-made ones, each with the reason a reader of the counters expects."""
    lidar = hp.samples("sensor/lidar/LIDAR_TOP")[0]
    h = msgpack.unpackb(lidar[0])

    def reason(name, header, payload):
        with pytest.raises(m.DecodeError) as info:
            decoder_of(name)(header, payload)
        return info.value.reason

    zero_q = {**h, "m": {**h["m"], "rotation": [0.0, 0.0, 0.0, 0.0]}}
    assert reason("sensor/lidar/LIDAR_TOP", msgpack.packb(zero_q), lidar[1]) == "range"
    assert reason("sensor/lidar/LIDAR_TOP", msgpack.packb({**h, "s": -1}), lidar[1]) == "range"
    # a negative sample index: once accepted here, it made sync's frame record raise (found by the fuzz above)
    bad_index = {**h, "m": {**h["m"], "sample_index": -514364373965856316}}
    assert reason("sensor/lidar/LIDAR_TOP", msgpack.packb(bad_index), lidar[1]) == "range"
    wrap = {**h, "a": [["points", "<f4", [2 ** 32, 2 ** 32]]]}  # int64 product wraps to 0 == an empty payload
    assert reason("sensor/lidar/LIDAR_TOP", msgpack.packb(wrap), b"") in ("array_size", "shape")
    bundle = hp.samples("bundle")[0]
    hb = msgpack.unpackb(bundle[0])
    hb["m"]["plan"]["slop_s"] = float("nan")
    assert reason("bundle", msgpack.packb(hb), bundle[1]) == "non_finite"
    cam = hp.samples("sensor/camera/CAM_FRONT")[0]
    assert reason("sensor/camera/CAM_BACK", *cam) == "garbage"  # a CAM_FRONT frame on the CAM_BACK topic
    det = hp.samples("detections")[0]
    hd = msgpack.unpackb(det[0])
    hd["m"]["class_name"][0] = "dragon"
    assert reason("detections", msgpack.packb(hd), det[1]) == "range"
    deep = None
    for _ in range(1000):
        deep = [deep]
    assert reason("plan", msgpack.packb({**msgpack.unpackb(hp.samples("plan")[0][0]), "m": {"x": deep}}), b"") \
        == "garbage"


# --------------------------------------------------------------------------------------- huge declared sizes
def _huge_headers():
    """Headers declaring far more than their payload holds: 10^12 float32 points, a 2^32 x 2^32 image, a JPEG
    whose start-of-frame says 60000 x 60000 pixels."""
    lidar, cam = hp.samples("sensor/lidar/LIDAR_TOP")[0], hp.samples("sensor/camera/CAM_FRONT")
    h = msgpack.unpackb(lidar[0])
    out = [("sensor/lidar/LIDAR_TOP", msgpack.packb({**h, "a": [["points", "<f4", [10 ** 12, 5]]]}), lidar[1]),
           ("sensor/lidar/LIDAR_TOP", msgpack.packb({**h, "a": [["points", "<f4", [2 ** 62, 5]]]}), b"\0" * 64)]
    hr = msgpack.unpackb(cam[0][0])
    out.append(("sensor/camera/CAM_FRONT", msgpack.packb({**hr, "a": [["image", "|u1", [2 ** 32, 2 ** 32, 3]]]}),
                cam[0][1]))
    hj = msgpack.unpackb(cam[1][0])
    jpeg = bytearray(cam[1][1])
    sof = jpeg.index(b"\xff\xc0")
    jpeg[sof + 5:sof + 9] = (60000).to_bytes(2, "big") * 2  # declared height and width: 60000 x 60000
    hj["m"].update(height=60000, width=60000)
    out.append(("sensor/camera/CAM_FRONT", msgpack.packb({**hj, "a": [["jpeg", "|u1", [len(jpeg)]]]}), bytes(jpeg)))
    hj2 = {**hj, "m": {**hj["m"], "height": 16, "width": 24}}
    out.append(("camera_frame_decode", msgpack.packb({**hj2, "a": [["jpeg", "|u1", [len(jpeg)]]]}), bytes(jpeg)))
    return out


def test_huge_declared_sizes_allocate_nothing():
    """decode checks every declared size against the bytes present before it views or allocates anything: the
    peak of Python/numpy allocations while rejecting them stays far below even one such array."""
    cases = _huge_headers()
    tracemalloc.start()
    try:
        for name, header, payload in cases:
            decode = m.decode_camera_frame if name == "camera_frame_decode" else decoder_of(name)
            tracemalloc.reset_peak()
            base = tracemalloc.get_traced_memory()[0]
            with pytest.raises(m.DecodeError) as info:
                decode(header, payload)
            peak = tracemalloc.get_traced_memory()[1] - base
            assert info.value.reason in ("array_size", "shape", "image", "range"), info.value
            assert peak < 1 << 20, f"{name}: {peak} bytes allocated while rejecting {info.value}"
    finally:
        tracemalloc.stop()


def test_huge_declared_sizes_decode_under_a_small_address_space_limit():
    """The same payloads in a process whose address space may grow by only 256 MiB (RLIMIT_AS): allocating any
    of the declared arrays (4 TB of points, a 3.6 GB JPEG decode) would raise MemoryError; each is rejected."""
    script = textwrap.dedent('''
        import resource, sys
        sys.path.insert(0, "tests")
        import hostile_payloads as hp
        from test_hostile import _huge_headers, decoder_of
        from mmbev.transport import messages as m
        cases = _huge_headers()
        with open("/proc/self/status") as f:
            vm = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize"))
        resource.setrlimit(resource.RLIMIT_AS, (vm + (256 << 20), resource.RLIM_INFINITY))
        for name, header, payload in cases:
            decode = m.decode_camera_frame if name == "camera_frame_decode" else decoder_of(name)
            try:
                decode(header, payload)
            except m.DecodeError as err:
                print("rejected", name, err.reason)
    ''')
    env_path = f"tests:tests/unit/transport"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "PYTHONPATH": env_path}, cwd=hp.__file__.rsplit("/", 2)[0])
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.count("rejected") == len(_huge_headers()), out.stdout + out.stderr[-2000:]
