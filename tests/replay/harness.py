"""Process replay (openpilot style): one REAL service process (`python -m mmbev.cli service NAME --mode sync`) on a
Zenoh router at 127.0.0.1:<free port>, fed recorded inputs frame by frame in lockstep (the inputs of frame k, then
wait for its outputs, then frame k+1), its outputs normalised and compared with committed references.

Data (tests/replay/data/*.mcap): raw project channels in the recorder's framing (mcap_writer: topic = project
topic, each message messages.pack_blob(header, payload)), read with transport.mcap_raw.read_messages / decode_raw.
References (tests/replay/refs/<service>.json + .npz): per frame and output topic the message type, stamp, frame
id, validity, its metadata without the wall-clock fields, and its arrays.

Wall-clock fields are excluded from every comparison (WALL_KEYS): they measure this run's machine, not the
service's logic. Inputs are re-stamped when sent: exposure_wall_ns and ingest_wall_ns become the send instant
(as ingest stamps a live run), so a stage computing an age from them sees a fresh message, not one recorded
hours ago. Measured stage times the NEXT stage reads (the coordinator's latency model learns from the
detections' stage_s) are not re-stamped: they are the recorded ones, so its plans replay deterministically.

What depends on wall time, and how the replay keeps it out of the outputs compared:
- the coordinator's latency-aware planner learns from the detections' measured stage_s: recorded values
  (detections.mcap), so the same on every run; its live scorer's wall-time due dates feed only its status record;
- the fusion head waits a wall-clock window (0.25 s) for a frame's camera features before going LiDAR-only: the
  replay sends the camera features first, so the wait never expires;
- sync takes the images that arrived when a sweep is bundled, the coordinator and the lane poll the ego states
  that arrived: the side inputs are sent 0.3 s before the message that triggers the frame (lockstep);
- the mandatory lane's 10 Hz gate compares sensor stamps (every other 20 Hz sweep passes), not wall time;
- stage_s, walls, latencies and the wall instants are measured anew on every run: excluded (WALL_KEYS).
Found by running each replay and the whole regeneration twice: the references came out identical (arrays
bit-identical) apart from WALL_KEYS. Before the 0.3 s gap, one run of the coordinator differed at frame 1 in the 4th
digit (ego speed 8.3904 vs 8.3918: an ego state on the express topic overtaken by the detections).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
from mcap.writer import CompressionType, Writer

from mmbev.mesh.processes import free_port
from mmbev.transport.mcap_raw import RAW_SCHEMA_ENCODING, RAW_SCHEMA_TEXT, read_messages
from mmbev.transport import messages, runtime, topics

HERE = Path(__file__).resolve().parent
DATA, REFS = HERE / "data", HERE / "refs"

# metadata keys that hold wall-clock instants or durations measured on this run (never compared)
WALL_KEYS = frozenset({
    "exposure_wall_ns", "ingest_wall_ns",  # ingest's instants (the harness re-stamps them at send time)
    "bundle_wall_ns", "output_wall_ns", "walls",  # sync's and the fusion head's / lane's instants
    "stage_s", "e2e_latency_s", "mandatory_latency_s",  # durations measured on this run
})
BOX_ARRAYS = ("box_center", "box_size_wlh", "box_yaw", "box_velocity", "box_num_lidar_pts", "box_visibility",
              "box_score")
BOX_STRINGS = ("class_name", "instance_id", "attribute")


# --------------------------------------------------------------------------------------------- MCAP files
def write_mcap(path: Path, records: Iterable[tuple]) -> None:
    """records: (topic, header bytes, payload bytes), written as raw project channels in that order."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)  # the committed files: ZSTD packs fp16 BEV features best
        w.start(profile="mmbev", library="mmbev tests/replay")
        schemas, channels = {}, {}
        for i, (name, header, payload) in enumerate(records):
            pt = topics.topic(name).payload
            if pt not in schemas:
                schemas[pt] = w.register_schema(f"mmbev.{pt}", RAW_SCHEMA_ENCODING, RAW_SCHEMA_TEXT)
            if name not in channels:
                channels[name] = w.register_channel(name, f"mmbev.{pt}", schemas[pt],
                                                    {"payload_type": pt, "key_suffix": name})
            stamp = messages.decode_header(header)["s"]
            w.add_message(channels[name], stamp + i, messages.pack_blob(messages.Encoded(header, payload)), stamp)
        w.finish()


def read_mcap(path: Path, wanted=None) -> list:
    """[(topic, header bytes, payload bytes)] in file order."""
    out = []
    for _, ch, rec in read_messages(path, wanted):
        header, payload = messages.unpack_blob(rec.data)
        out.append((ch.topic, header, bytes(payload)))
    return out


def header_meta(header: bytes) -> dict:
    return messages.decode_header(header)["m"]


def restamp(header: bytes, payload: bytes, now_ns: int) -> messages.Encoded:
    """The message with its wall instants (exposure, ingest) set to now: it is sent as if fresh."""
    msg = messages.decode_message(header, payload)
    meta = dict(msg.meta)
    for k in ("exposure_wall_ns", "ingest_wall_ns"):
        if k in meta:
            meta[k] = now_ns
    return messages.encode_message(dataclasses.replace(msg, meta=meta, publish_ns=now_ns,
                                                       arrays={k: np.array(v) for k, v in msg.arrays.items()}))


# ------------------------------------------------------------------------------------------ the service
def _raw(header, payload):
    return messages.Encoded(bytes(header), bytes(payload))


class ServiceReplay:
    """Router + one service process + the test's node (a publisher per input topic with BLOCK congestion, a FIFO
    subscriber per output topic that keeps the raw header and payload)."""

    def __init__(self, service: str, inputs: Iterable[str], outputs: Iterable[str], rig: Optional[bytes] = None,
                 env: Optional[dict] = None, robot: str = "replay", extra_args=()):
        from service_procs import Proc
        self.service, self.robot = service, robot
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.env = dict(os.environ, MMBEV_ZENOH_CONNECT=self.endpoint, PYTHONUNBUFFERED="1",
                        MMBEV_METRICS__BASE_PORT="0", MMBEV_LANE__OPTIONAL_NICE="0", OMP_NUM_THREADS="1",
                        MMBEV_DETECTOR__THREADS="1", **(env or {}))
        self.env.pop("MMBEV_ZENOH_LISTEN", None)
        self.router = Proc(["-m", "mmbev.transport.router", "--listen", self.endpoint], self.env)
        self.router.wait_line("mmbev router listening", 30)
        self.node = runtime.Node("ingest", robot="replay-feeder", connect=[self.endpoint], handle_signals=False)
        self.node.__enter__()
        s = self.node.session
        self.pubs = {n: runtime.TopicPublisher(s, dataclasses.replace(topics.topic(n), congestion="block"), robot)
                     for n in inputs}
        self.subs = {n: runtime.TopicSubscriber(s, topics.topic(n), robot, queue="fifo", depth=1024, decoder=_raw)
                     for n in outputs}
        self.calib = None
        if rig is not None:  # the recorded calibration (queryable: the stage asks for it when it starts)
            self.calib = runtime.TopicPublisher(s, topics.topic("calibration"), robot)
            self.calib.put_encoded(messages.Encoded(*rig[:2]))
        self.proc = Proc(["-m", "mmbev.cli", "service", service, "--robot", robot, *extra_args], self.env)
        watcher = runtime.AliveWatcher(s, robot)
        ok = watcher.wait_for(lambda alive: service in alive, 120)
        watcher.close()
        assert ok, f"{service} did not come up: {self.proc.drain()[-20:]}"
        # some stages announce before they subscribe: every input must reach a subscriber before frame 0 goes
        deadline = time.monotonic() + 60
        while not all(p._publisher.matching_status.matching for p in self.pubs.values()):
            assert time.monotonic() < deadline, f"{service}: inputs not subscribed: {self.proc.drain()[-20:]}"
            time.sleep(0.05)

    def send(self, name: str, header: bytes, payload: bytes, fresh: bool = True) -> None:
        enc = restamp(header, payload, time.time_ns()) if fresh else messages.Encoded(header, payload)
        self.pubs[name].put_encoded(enc)

    def wait(self, name: str, frame=None, timeout: float = 60.0, stamp: Optional[int] = None) -> messages.Encoded:
        """The next output on `name` (of `frame` / sensor `stamp` when given; earlier ones are skipped)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.subs[name].recv(timeout=0.2)
            if got is None:
                assert self.proc.popen.poll() is None, f"{self.service} exited: {self.proc.drain()[-20:]}"
                continue
            h = messages.decode_header(got.header)
            if (frame is None or h["m"].get("frame") == frame) and (stamp is None or h["s"] == stamp):
                return got
        raise AssertionError(f"{self.service}: no {name} for frame {frame} / stamp {stamp} within {timeout} s; "
                             f"output: {self.proc.drain()[-15:]}")

    def check_status(self, timeout_s: float = 10.0) -> dict:
        """The service's first status record after the last input: AssertionError when it refused an input
        (decode_errors: a replay input its decoder rejects would only show as a slow or skipped frame) or waited
        one out (a counter named *timeout*). Returns its inputs."""
        from mmbev.mesh import decoders
        after, deadline = time.time_ns(), time.monotonic() + timeout_s
        key = topics.status_topic(self.service).key(self.robot)
        while time.monotonic() < deadline:
            for reply in self.node.session.get(key, timeout=1.0):
                if reply.ok is None:
                    continue
                sample = reply.ok
                st = decoders.decode_status(sample.attachment.to_bytes() if sample.attachment is not None else b"",
                                            sample.payload.to_bytes())
                if st.stamp_ns > after:
                    ins, counters = st.meta.get("inputs") or {}, st.meta.get("counters") or {}
                    refused = {n: r["decode_errors"] for n, r in ins.items() if n in self.pubs and r["decode_errors"]}
                    waited = {k: v for k, v in counters.items() if "timeout" in k}
                    assert not refused and not waited, f"{self.service} refused inputs {refused} / waited {waited}"
                    return ins
            time.sleep(0.2)
        raise AssertionError(f"{self.service}: no status record within {timeout_s} s")

    def close(self) -> None:
        for x in [*self.pubs.values(), *self.subs.values(), *([self.calib] if self.calib else [])]:
            x.close()
        self.node.close()
        code = self.proc.stop(timeout=15, strict=False)
        self.router.stop(strict=False)
        return code

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        try:
            if exc_type is None:
                self.check_status()
        finally:
            self.close()


# --------------------------------------------------------------------------------- normalise and compare
def _plain(value):
    """Metadata made JSON-comparable, wall-clock keys dropped at every level."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in sorted(value.items()) if k not in WALL_KEYS}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    return value


def normalise(outputs: list) -> tuple[list, dict]:
    """outputs: [{topic: Encoded}] per frame -> (JSON records, arrays {"k/topic/name": array})."""
    records, arrays = [], {}
    for k, per_topic in enumerate(outputs):
        rec = {}
        for name, enc in sorted(per_topic.items()):
            msg = messages.decode_message(enc.header, enc.payload)
            rec[name] = {"type": msg.message_type, "stamp_ns": msg.stamp_ns, "frame_id": msg.frame_id,
                         "valid": msg.valid, "encoding": msg.encoding, "meta": _plain(msg.meta),
                         "arrays": {a: [str(v.dtype), list(v.shape)] for a, v in msg.arrays.items()}}
            for a, v in msg.arrays.items():
                arrays[f"{k}/{name}/{a}"] = np.array(v)
        records.append(rec)
    return records, arrays


def save_refs(service: str, outputs: list, arrays_in: Optional[str] = None) -> None:
    """refs/<service>.json, and the arrays in refs/<service>.npz, or, where the outputs ARE the next stage's
    committed input (`arrays_in`, a data/ file written from the same outputs), read from that file: one copy."""
    records, arrays = normalise(outputs)
    REFS.mkdir(parents=True, exist_ok=True)
    doc = {"service": service, "frames": records, "wall_clock_fields_excluded": sorted(WALL_KEYS)}
    if arrays_in:
        doc["arrays_in"] = f"data/{arrays_in}"
        assert _arrays_of_file(DATA / arrays_in, records).keys() == arrays.keys(), "arrays_in does not match"
        (REFS / f"{service}.npz").unlink(missing_ok=True)
    else:
        np.savez_compressed(REFS / f"{service}.npz", **arrays)
    (REFS / f"{service}.json").write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")


def _arrays_of_file(path: Path, records: list) -> dict:
    """The arrays of the messages of `path` in the layout normalise() gives: frame k = the k-th message of each
    of the records' topics."""
    per_topic: dict = {}
    for name, header, payload in read_mcap(path):
        per_topic.setdefault(name, []).append(messages.decode_message(header, payload))
    out = {}
    for k, rec in enumerate(records):
        for name in rec:
            for a, v in per_topic[name][k].arrays.items():
                out[f"{k}/{name}/{a}"] = np.array(v)
    return out


def load_refs(service: str) -> tuple[list, dict]:
    doc = json.loads((REFS / f"{service}.json").read_text())
    if "arrays_in" in doc:
        return doc["frames"], _arrays_of_file(HERE / doc["arrays_in"], doc["frames"])
    with np.load(REFS / f"{service}.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return doc["frames"], arrays


@dataclasses.dataclass(frozen=True)
class Tolerance:
    atol: float = 1e-4
    rtol: float = 1e-4
    centre_m: float = 0.05  # boxes: matched by centre within this distance
    meta_rtol: float = 1e-6  # float metadata


def _close_meta(a, b, tol: Tolerance, path: str, diffs: list) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                diffs.append(f"{path}.{k}: only in {'reference' if k in a else 'output'}")
            else:
                _close_meta(a[k], b[k], tol, f"{path}.{k}", diffs)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            diffs.append(f"{path}: length {len(b)} != reference {len(a)}")
        else:
            for i, (x, y) in enumerate(zip(a, b)):
                _close_meta(x, y, tol, f"{path}[{i}]", diffs)
    elif isinstance(a, float) or isinstance(b, float):
        if not (isinstance(a, (int, float)) and isinstance(b, (int, float))
                and (np.isclose(a, b, rtol=tol.meta_rtol, atol=1e-9) or (np.isnan(a) and np.isnan(b)))):
            diffs.append(f"{path}: {b!r} != reference {a!r}")
    elif a != b:
        diffs.append(f"{path}: {b!r} != reference {a!r}")


def _match_boxes(ref: dict, got: dict, tol: Tolerance, where: str, diffs: list) -> None:
    """Boxes matched greedily by centre (nearest first) among boxes of the same class (a detector may put boxes of
    two classes on one centre); matched pairs compared field by field, the strings exactly."""
    rc, gc = ref.get("box_center", np.zeros((0, 3))), got.get("box_center", np.zeros((0, 3)))
    if len(rc) != len(gc):
        diffs.append(f"{where}: {len(gc)} boxes, reference {len(rc)}")
        return
    if not len(rc):
        return
    d = np.linalg.norm(rc[:, None, :] - gc[None, :, :], axis=2)
    if "class_name" in ref and "class_name" in got:
        same = np.array(ref["class_name"], dtype=object)[:, None] == np.array(got["class_name"], dtype=object)[None, :]
        d = np.where(same, d, np.inf)
    pairs, used_r, used_g = [], set(), set()
    for flat in np.argsort(d, axis=None):
        i, j = np.unravel_index(flat, d.shape)
        if i in used_r or j in used_g or d[i, j] > tol.centre_m:
            continue
        pairs.append((i, j))
        used_r.add(i)
        used_g.add(j)
    unmatched = sorted(set(range(len(rc))) - used_r)
    for i in unmatched:
        diffs.append(f"{where}: reference box {i} ({ref.get('class_name', ['?'] * (i + 1))[i]}) at "
                     f"{np.round(rc[i], 3).tolist()} has no output box of its class within {tol.centre_m} m "
                     f"(nearest {d[i].min():.3f} m)")
    for i, j in pairs:
        for name in BOX_ARRAYS[1:]:
            if name in ref and not np.allclose(ref[name][i], got[name][j], atol=tol.atol, rtol=tol.rtol,
                                               equal_nan=True):
                diffs.append(f"{where}: box {i} {name} {got[name][j]} != reference {ref[name][i]}")
        for name in BOX_STRINGS:
            if name in ref and ref[name][i] != got[name][j]:
                diffs.append(f"{where}: box {i} {name} {got[name][j]!r} != reference {ref[name][i]!r}")


def compare(service: str, outputs: list, tol: Tolerance = Tolerance()) -> None:
    """AssertionError listing every difference between `outputs` and the committed references."""
    ref_records, ref_arrays = load_refs(service)
    records, arrays = normalise(outputs)
    diffs: list = []
    if len(records) != len(ref_records):
        diffs.append(f"{len(records)} frames, reference {len(ref_records)}")
    for k, (ref, got) in enumerate(zip(ref_records, records)):
        if sorted(ref) != sorted(got):
            diffs.append(f"frame {k}: topics {sorted(got)} != reference {sorted(ref)}")
        for name in sorted(set(ref) & set(got)):
            r, g = dict(ref[name]), dict(got[name])
            where = f"frame {k} {name}"
            rm, gm = r.pop("meta"), g.pop("meta")
            r_box = {s: rm.pop(s) for s in BOX_STRINGS if s in rm and "box_center" in r["arrays"]}
            g_box = {s: gm.pop(s) for s in BOX_STRINGS if s in gm and "box_center" in g["arrays"]}
            _close_meta(rm, gm, tol, f"{where} meta", diffs)
            ra, ga = r.pop("arrays"), g.pop("arrays")
            _close_meta(r, g, tol, where, diffs)
            boxes_r = {**{a: ref_arrays[f"{k}/{name}/{a}"] for a in BOX_ARRAYS if a in ra}, **r_box}
            boxes_g = {**{a: arrays[f"{k}/{name}/{a}"] for a in BOX_ARRAYS if a in ga}, **g_box}
            if boxes_r or boxes_g:
                _match_boxes(boxes_r, boxes_g, tol, where, diffs)
            for a in sorted(set(ra) | set(ga)):
                if a in BOX_ARRAYS:
                    continue
                if a not in ra or a not in ga:
                    diffs.append(f"{where}: array {a} only in {'reference' if a in ra else 'output'}")
                    continue
                x, y = ref_arrays[f"{k}/{name}/{a}"], arrays[f"{k}/{name}/{a}"]
                if x.shape != y.shape or x.dtype != y.dtype:
                    diffs.append(f"{where}: array {a} {y.dtype}{list(y.shape)} != reference {x.dtype}{list(x.shape)}")
                elif x.dtype.kind in "fc":
                    if not np.allclose(x, y, atol=tol.atol, rtol=tol.rtol, equal_nan=True):
                        err = np.abs(x.astype(float) - y.astype(float))
                        diffs.append(f"{where}: array {a} differs, max abs error {np.nanmax(err):.3g} "
                                     f"({int((err > tol.atol + tol.rtol * np.abs(x)).sum())} elements)")
                elif not np.array_equal(x, y):
                    diffs.append(f"{where}: array {a} differs in {int((x != y).sum())} elements")
    assert not diffs, f"{service}: {len(diffs)} differences from tests/replay/refs/{service}.*:\n  " + \
        "\n  ".join(diffs[:40])
