"""Hostile inputs at volume, service level: real service processes on real Zenoh (a router on a free loopback port)
take >= 1000 hostile payloads on every input topic, stay up, keep processing valid messages, and account for every
payload on their status record.

Each stage runs under its own robot id (so none feeds another; the test process is the only publisher of its
inputs): sync ("hx1", sync mode: every sensor topic a FIFO), both encoders ("hx2", sync mode), the fusion head
("hx3", sync mode) and the coordinator ("hx4"), classical detector (no model to load). The payloads are those of
tests/hostile_payloads.py that the topic's decoder (mmbev.mesh.decoders, the one the service subscribes with)
rejects, so the test knows each one's reason. They go in rounds: per round 10 hostile payloads on each input topic
of a stage, then one valid message that the stage must turn into its output (a bundle, features, detections, a
criticality record) before the next round starts — 100 rounds, so every stage shows 100 times that it still works
after hostile input.

Counted on status/<service>, per input topic (deltas from a status taken once every stage answered a valid warm-up
message, i.e. every subscription was matched): received == everything sent to it, and every hostile payload is
either rejected (decode_errors, per reason, == what the test's own decode says when none went unread) or unread:
`skipped` by the queue's policy (a ring of one by design: config/update, where each update is the whole config and
the newest wins; the coordinator's detections) or still `pending` (sent after the last frame that read the topic).
Only on a ring over a DROP topic may zenoh itself drop what a reader starved past runtime.LATEST_SLACK samples
never saw (the column "hostile received" shows it; it stays at 1000 unless the machine is saturated).
"""
from __future__ import annotations

import collections
import dataclasses
import os
import threading
import time
import zlib

import numpy as np
import pytest

import hostile_payloads as hp
from mmbev.core.sensors import LidarSweep, rig_to_dict
from mmbev.mesh import decoders
from mmbev.mesh.processes import free_port
from mmbev.core.geometry import BevGrid
from mmbev.transport import messages as m
from mmbev.transport import runtime, topics
from service_procs import Proc

pytestmark = pytest.mark.slow

PER_TOPIC = 1000
BATCH = 10  # hostile payloads per input topic per round
ROUNDS = PER_TOPIC // BATCH
RING_GAP_S = 0.002  # between payloads on a ring-of-one topic the stage reads with recv (coordinator's detections)
CAMS = tuple(hp.rig().cameras)

# robot -> (services, their inputs: topic -> "fifo" | "ring")
STAGES = {
    "hx1": (("sync",), {"sensor/lidar/LIDAR_TOP": "fifo", **{f"sensor/camera/{c}": "fifo" for c in CAMS},
                        "plan": "fifo", "detections": "fifo", "config/update": "ring"}),
    "hx2": (("lidar_encoder", "camera_encoder"), {"bundle": "fifo", "config/update": "ring"}),
    "hx3": (("fusion_head",), {"feature/lidar": "fifo", "feature/camera": "fifo", "config/update": "ring"}),
    "hx4": (("coordinator",), {"detections": "ring", "truth": "fifo", "detections/mandatory": "fifo",
                               "sensor/ego": "fifo", "config/update": "ring"}),
}


def hostile(name: str, n: int, seed: int) -> list:
    """n payloads for topic `name` that its decoder rejects, with the reason each is rejected for."""
    rng = np.random.default_rng(seed)
    decode = decoders.decoder(name) or m.CODECS[topics.topic(name).payload].decode
    out = []
    while len(out) < n:
        header, payload = hp.mutate(rng, name)
        try:
            decode(header, payload)
        except m.DecodeError as err:
            out.append((header, payload, err.reason))
    return out


class Feeder:
    """The test's side of one robot: a publisher per input (BLOCK congestion: the test must not lose what it
    sends, so every count is exact), a FIFO subscriber per output, the calibration, the status records."""

    def __init__(self, node, robot: str, inputs_: dict, outputs: tuple):
        self.robot, self.session = robot, node.session
        self.pubs = {name: self._pub(name) for name in inputs_}
        self.outs = {name: runtime.TopicSubscriber(node.session, topics.topic(name), robot, queue="fifo", depth=1024)
                     for name in outputs}
        self.status = {}
        self.calib = runtime.TopicPublisher(node.session, topics.topic("calibration"), robot)
        self.calib.put(m.Message("calibration", time.time_ns(), "ego", meta={"rig": rig_to_dict(hp.rig())}))
        self.sent = collections.Counter()  # topic -> every payload sent (hostile and valid)
        self.expected = collections.defaultdict(collections.Counter)  # topic -> reason -> hostile sent

    def _pub(self, name):
        t = dataclasses.replace(topics.topic(name), congestion="block", queryable=False)
        return runtime.TopicPublisher(self.session, t, self.robot)

    def send(self, name, header, payload, reason=None):
        self.pubs[name].put_encoded(m.Encoded(header, payload))
        self.sent[name] += 1
        if reason is not None:
            self.expected[name][reason] += 1

    def put(self, name, encoded):
        self.pubs[name].put_encoded(encoded)
        self.sent[name] += 1

    def wait(self, name, frame, timeout=20.0):
        """The output of `frame` on topic `name` (older ones are skipped; frame None: the next one)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.outs[name].recv(timeout=min(0.2, timeout))
            if msg is not None and (frame is None or (msg.meta or {}).get("frame") == frame):
                return msg
        raise AssertionError(f"{self.robot}: no {name} for frame {frame} within {timeout} s")


def _record(frame):
    return {"frame": frame, "exposure_wall_ns": time.time_ns(), "t": [411.3, 1180.9, 0.0],
            "q": [0.57, -0.0, 0.01, 0.82], "stage_s": {}, "walls": {}}


def _sweep(k):
    stamp = hp.T0 + (k + 1) * 50_000_000
    pts = np.random.default_rng(k).normal(size=(64, 5)).astype(np.float32) * 5
    return m.encode_lidar_sweep(LidarSweep("LIDAR_TOP", stamp, pts, hp.pose(stamp), False),
                                meta={"exposure_wall_ns": time.time_ns()})


def _detections(k):
    return m.encode_detections(m.Detections(hp.T0 + (k + 1) * 50_000_000, [], meta=_record(k)))


def _batch(feeder, payloads, names, k, gap=None):
    for name in names:
        for header, payload, reason in payloads[name][k * BATCH:(k + 1) * BATCH]:
            feeder.send(name, header, payload, reason)
            if gap and gap.get(name):
                time.sleep(gap[name])


def flush_sync(f, frame, timeout):
    """A valid sweep; sync bundles it (numbering bundles itself) and, in sync mode, waits for its detections."""
    f.put("sensor/lidar/LIDAR_TOP", _sweep(frame))
    try:
        bundle = f.wait("bundle", None, timeout)
    except AssertionError:
        for k in range(frame + 2):  # a bundle the test did not see (its subscription not matched yet) waits too
            f.put("detections", _detections(k))
        raise
    f.put("detections", _detections(bundle.meta["frame"]))


def flush_encoders(f, frame, timeout):
    pts = np.random.default_rng(frame).normal(size=(64, 5)).astype(np.float32) * 5
    f.put("bundle", m.encode_message(m.Message("bundle", hp.T0 + frame, str(frame), {"points": pts}, _record(frame))))
    f.wait("feature/lidar", frame, timeout)
    f.wait("feature/camera", frame, timeout)


def flush_fusion(f, frame, timeout):
    pc = hp.cfg().pipeline
    s = BevGrid(pc.bev_cell_m, pc.bev_range_m).size
    arrays, strings = m.boxes_to_arrays([])
    f.put("feature/camera", m.encode_message(m.Message("camera_features", hp.T0 + frame, "ego",
                                                       {"bev": np.zeros((3, s, s), np.float16)}, _record(frame))))
    f.put("feature/lidar", m.encode_message(m.Message(
        "lidar_features", hp.T0 + frame, "ego", {**arrays, "occupancy": np.zeros((s, s), np.uint8)},
        {**_record(frame), **strings, "detector": "classical"})))
    f.wait("detections", frame, timeout)


def flush_coordinator(f, frame, timeout):
    time.sleep(RING_GAP_S)  # detections is a ring of one there: the hostile one before is looked at first
    f.put("detections", _detections(frame))
    f.wait("criticality", frame, timeout)


# robot -> (the valid message(s) the stage must answer, what it answers on, the input topics in send order)
FLUSH = {"hx1": (flush_sync, ("bundle",)), "hx2": (flush_encoders, ("feature/lidar", "feature/camera")),
         "hx3": (flush_fusion, ("detections",)), "hx4": (flush_coordinator, ("criticality",))}
GAPS = {"hx4": {"detections": RING_GAP_S}}


def warm_up(f, robot, timeout_s=60.0) -> int:
    """Valid messages until the stage answers one (every subscription on both sides matched); the first frame
    number left for the rounds."""
    deadline, frame = time.monotonic() + timeout_s, 0
    while True:
        try:
            FLUSH[robot][0](f, frame, 1.0)
            return frame + 1
        except AssertionError:
            frame += 1
            if time.monotonic() > deadline:
                raise


def rounds(f, robot, payloads, first_frame):
    """ROUNDS times: BATCH hostile payloads on every input topic, then the valid flush the stage must answer."""
    for k in range(ROUNDS):
        _batch(f, payloads, list(STAGES[robot][1]), k, gap=GAPS.get(robot))
        FLUSH[robot][0](f, first_frame + k, 20.0)


def _status(node, robot, service, timeout=1.0):
    best = None
    for reply in node.session.get(topics.status_topic(service).key(robot), timeout=timeout):
        if reply.ok is not None:
            s = reply.ok
            msg = decoders.decode_status(s.attachment.to_bytes() if s.attachment is not None else b"",
                                       s.payload.to_bytes())
            if best is None or msg.stamp_ns > best.stamp_ns:
                best = msg
    return best


def _statuses(node, procs, after_ns, timeout_s=30.0) -> dict:
    """service -> the inputs of its first status record published after `after_ns` (wall clock)."""
    robot_of = {svc: robot for robot, (services, _) in STAGES.items() for svc in services}
    out, deadline = {}, time.monotonic() + timeout_s
    while len(out) < len(procs):
        for service in procs:
            if service not in out:
                st = _status(node, robot_of[service], service, timeout=0.5)
                if st is not None and st.stamp_ns > after_ns:
                    out[service] = st.meta.get("inputs") or {}
        assert time.monotonic() < deadline, f"no fresh status from {sorted(set(procs) - set(out))}"
        time.sleep(0.1)
    return out


def delta(now: dict, before: dict) -> dict:
    """Per input: received, skipped and decode_errors since `before`."""
    out = {}
    for name, rec in now.items():
        b = before.get(name, {})
        errors = {r: n - b.get("decode_errors", {}).get(r, 0) for r, n in rec.get("decode_errors", {}).items()}
        out[name] = {"received": rec.get("received", 0) - b.get("received", 0),
                     "skipped": rec.get("skipped", 0) - b.get("skipped", 0), "pending": rec.get("pending", 0),
                     "decode_errors": {r: n for r, n in errors.items() if n}}
    return out


@pytest.fixture
def network():
    """A router on a free loopback port; yields (endpoint, start(name, *args, **env) -> Proc of `mmbev service`)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, MMBEV_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1", MMBEV_DETECTOR__KIND="classical",
               MMBEV_LANE__OPTIONAL_NICE="0", MMBEV_METRICS__BASE_PORT="0", MMBEV_PIPELINE__ROI="false",
               MMBEV_PIPELINE__PACE="false")
    env.pop("MMBEV_ZENOH_LISTEN", None)
    procs = {}
    router = Proc(["-m", "mmbev.transport.router", "--listen", endpoint], env)
    router.wait_line("mmbev router listening", 30)

    def start(service, *args, **extra):
        procs[service] = Proc(["-m", "mmbev.cli", "service", service, *args], dict(env, **extra))
        return procs[service]
    yield endpoint, start
    for p in procs.values():
        p.stop(strict=False)
    router.stop(strict=False)


@pytest.fixture
def mesh(network):
    endpoint, start = network
    procs = {service: start(service, "--robot", robot, *(["--mode", "sync"] if service != "coordinator" else []))
             for robot, (services, _) in STAGES.items() for service in services}
    return endpoint, procs


def test_services_survive_and_count_every_hostile_payload(mesh):
    endpoint, procs = mesh
    t0 = time.monotonic()
    names = {name for _, ins in STAGES.values() for name in ins}  # one stream per topic, whichever stage reads it
    per_topic = {name: hostile(name, PER_TOPIC, seed=zlib.crc32(name.encode())) for name in sorted(names)}
    payloads = {robot: {name: per_topic[name] for name in ins} for robot, (_, ins) in STAGES.items()}
    generated_s = time.monotonic() - t0
    with runtime.Node("ingest", robot="hx0", connect=[endpoint], handle_signals=False) as node:
        feeders = {robot: Feeder(node, robot, ins, FLUSH[robot][1]) for robot, (_, ins) in STAGES.items()}
        for robot, (services, _) in STAGES.items():  # alive = subscribed (each stage announces after that)
            watcher = runtime.AliveWatcher(node.session, robot)
            assert watcher.wait_for(lambda alive, s=set(services): s <= alive, 90), \
                (robot, watcher.alive, {s: procs[s].drain()[-10:] for s in services})
            watcher.close()
        errors, first = [], {}

        def in_threads(fn):
            def run(robot):
                try:
                    fn(robot)
                except BaseException as err:  # noqa: BLE001 -- reported below with the services' output
                    errors.append((robot, err))
            threads = [threading.Thread(target=run, args=(r,)) for r in STAGES]
            for t in threads:
                t.start()
            for t in threads:
                t.join(timeout=240)
            assert not errors, (errors, {s: p.drain()[-15:] for s, p in procs.items()})
        # until each stage has answered a valid message, some of what is sent may find no subscriber yet
        in_threads(lambda robot: first.__setitem__(robot, warm_up(feeders[robot], robot)))
        base = _statuses(node, procs, after_ns=time.time_ns())  # what the counters held before the first payload
        for f in feeders.values():
            f.sent.clear()
        started_s = time.monotonic() - t0
        in_threads(lambda robot: rounds(feeders[robot], robot, payloads[robot], first[robot]))
        flooded_s = time.monotonic() - t0

        # every service alive, and its status record accounts for every payload on every input
        table, deadline = [], time.monotonic() + 30
        for robot, (services, ins) in STAGES.items():
            f = feeders[robot]
            for service in services:
                assert procs[service].popen.poll() is None, (service, procs[service].drain()[-20:])
                before = base[service]
                while True:
                    st = _status(node, robot, service)
                    got = delta(st.meta["inputs"] if st is not None else {}, before)
                    if all(got.get(n, {}).get("received") == f.sent[n] for n in ins) or time.monotonic() > deadline:
                        break
                    time.sleep(0.3)
                for name, queue in ins.items():
                    rec = got.get(name)
                    assert rec is not None, (service, name, sorted(got))
                    rejected, hostile_sent = sum(rec["decode_errors"].values()), sum(f.expected[name].values())
                    valid_sent, lost = f.sent[name] - hostile_sent, f.sent[name] - rec["received"]
                    unread = rec["skipped"] + rec["pending"]
                    if queue == "ring" and topics.topic(name).congestion == "drop":
                        # a ring over a DROP topic: past runtime.LATEST_SLACK unread samples (a reader starved
                        # that long) zenoh drops before anything can count them; never a valid one (the test
                        # waits for each to be answered)
                        assert 0 <= lost <= hostile_sent, (service, name, rec, f.sent[name])
                    else:
                        assert lost == 0, (service, name, rec, f.sent[name])
                    assert rejected + unread + lost == hostile_sent, (service, name, rec)
                    assert all(rec["decode_errors"].get(r, 0) <= n for r, n in f.expected[name].items())
                    if unread == lost == 0:
                        assert rec["decode_errors"] == dict(f.expected[name]), (service, name, rec)
                    table.append((service, name, hostile_sent, rec["received"] - valid_sent, rejected,
                                  rec["skipped"], rec["pending"], valid_sent, dict(rec["decode_errors"])))
        for service, p in procs.items():
            assert p.popen.poll() is None, (service, p.drain()[-20:])
            # logged once per kind of error: one "dropped a message" line per (topic, reason), not per message
            lines = [ln for ln in p.drain() if "dropped a message" in ln]
            kinds = {(ln.split(": dropped")[0].rsplit(" ", 1)[-1], ln.split("(", 1)[1].split(")")[0]) for ln in lines}
            assert len(lines) == len(kinds), (service, lines[:10])
        for f in feeders.values():
            for s in f.outs.values():
                s.close()
            for pub in [*f.pubs.values(), f.calib]:
                pub.close()
    print(f"\nhostile payloads: generated in {generated_s:.1f} s, every stage answering at {started_s:.1f} s, "
          f"{ROUNDS} rounds done at {flooded_s:.1f} s")
    print("service | topic | hostile sent | hostile received | rejected (decode_errors) | skipped unread | "
          "pending unread | valid sent | reasons")
    for row in table:
        print(" | ".join(str(v) for v in row))


def test_the_control_plane_counts_hostile_latest_value_replies(network, tmp_path):
    """The control plane's Zenoh inputs are latest-value replies: `config` when it starts (restoring a store) and
    every /v1/.../latest request. A hostile queryable answers each of them with the next hostile payload: the
    control plane starts anyway (a fresh store), answers 404 to every request, counts each reply per topic and
    reason on its status record (query_errors), and serves a valid reply afterwards."""
    import httpx
    endpoint, start = network
    robot, port = "hx5", free_port()
    replies = {"detections": iter(hostile("detections", PER_TOPIC, 7) + [(*map(bytes, _detections(99)), None)]),
               "config": iter(hostile("config", 10 ** 4, 8))}
    served = collections.Counter()
    expected = collections.Counter()

    def answer(name):
        def reply(query):
            header, payload, reason = next(replies[name])
            served[name] += 1
            if reason is not None:
                expected[f"{name}: {reason}"] += 1
            query.reply(topics.key(name, robot), payload, attachment=header)
        return reply
    with runtime.Node("ingest", robot="hx0", connect=[endpoint], handle_signals=False) as node:
        queryables = [node.session.declare_queryable(topics.key(n, robot), answer(n), complete=True)
                      for n in replies]
        control = start("control", "--robot", robot, MMBEV_CONTROL__PORT=str(port))
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0) as client:
            deadline = time.monotonic() + 90
            while True:
                try:
                    assert client.get("/v1/config").json()["version"] == 1  # a fresh store: nothing restored
                    break
                except httpx.HTTPError:
                    assert time.monotonic() < deadline and control.popen.poll() is None, control.drain()[-20:]
                    time.sleep(0.2)
            codes = collections.Counter(client.get("/v1/detections/latest").status_code for _ in range(PER_TOPIC))
            assert codes == {404: PER_TOPIC}, codes
            valid = client.get("/v1/detections/latest")  # the next reply is a valid one
            assert valid.status_code == 200 and valid.json()["meta"]["frame"] == 99, (
                valid.text, served, control.drain()[-10:])
            deadline = time.monotonic() + 20
            while True:
                st = _status(node, robot, "control")
                got = (st.meta.get("query_errors") or {}) if st is not None else {}
                counted = {k: v for k, v in got.items() if k.startswith("detections: ")}
                if sum(counted.values()) >= PER_TOPIC or time.monotonic() > deadline:
                    break
                time.sleep(0.3)
        for q in queryables:
            q.undeclare()
    assert control.popen.poll() is None, control.drain()[-20:]
    assert counted == {k: v for k, v in expected.items() if k.startswith("detections: ")}, (counted, expected)
    config_errors = sum(v for k, v in got.items() if k.startswith("config: "))
    assert config_errors == served["config"] >= 1  # every restore attempt's reply counted
    lines = [ln for ln in control.drain() if "latest-value reply dropped" in ln]
    assert len(lines) == len(got)  # once per topic and reason
    print(f"\ncontrol | detections (latest-value replies) | {PER_TOPIC} | {sum(counted.values())} | 0 | 1 | "
          f"{counted}\ncontrol | config (restore at start) | {served['config']} | {config_errors} | 0 | 0 |")
