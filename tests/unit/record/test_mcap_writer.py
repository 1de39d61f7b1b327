"""The MCAP recorder (mmbev.record.mcap_writer): raw project messages and their Foxglove forms in one file, with
schemas; what a bad message leaves; a writer killed with SIGKILL leaves a file that reads back up to the crash."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from mmbev.record.mcap_writer import DEFAULT_TOPICS, McapRecorder, decode_foxglove, expand_topics
from mmbev.transport.mcap_raw import decode_raw, read_messages, recording_summary
from mmbev.transport import messages

from conftest import T0, cfg, instant

HERE = Path(__file__).parent


def record(path, items, **kw):
    with McapRecorder(path, cfg().criticality, **kw) as rec:
        for i, (name, enc) in enumerate(items):
            rec.write(name, enc.header, enc.payload, log_time_ns=T0 + i)
    return rec


def test_one_file_holds_raw_channels_and_foxglove_channels_with_schemas(tmp_path):
    items = instant()
    rec = record(tmp_path / "run.mcap", items)
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # a closed file has its summary
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in channels.values()}
        assert schemas["sensor/lidar/LIDAR_TOP"] == "mmbev.lidar_sweep"
        assert channels["sensor/lidar/LIDAR_TOP"].message_encoding == "mmbev.lidar_sweep"
        assert schemas["detections/mandatory"] == "mmbev.detections"
        assert schemas["/lidar/LIDAR_TOP"] == "foxglove.PointCloud"
        assert schemas["/camera/CAM_FRONT"] == "foxglove.CompressedImage"
        assert schemas["/detections"] == schemas["/plan"] == "foxglove.SceneUpdate"
        assert schemas["/tf"] == "foxglove.FrameTransform"
        assert channels["/plan"].message_encoding == "protobuf"
        assert channels["bundle"].metadata["arrays"] == "omitted"
        counts = {channels_by_id.topic: n for channels_by_id, n in
                  ((summary.channels[i], n) for i, n in summary.statistics.channel_message_counts.items())}
        assert counts == dict(rec.counts)
        assert counts["/tf"] == 1 + 7  # the ego state, and the rig's seven sensors once
        raw = {ch.topic: m for _, ch, m in reader.iter_messages() if not ch.topic.startswith("/")}
    # the raw bytes as they came: the blob unpacks to the header and payload that were sent
    sent = dict(items)
    for name in ("sensor/lidar/LIDAR_TOP", "detections", "plan", "sensor/camera/CAM_BACK"):
        header, payload = messages.unpack_blob(raw[name].data)
        assert header == sent[name].header and bytes(payload) == bytes(sent[name].payload)
        assert raw[name].publish_time == T0
    h, msg = decode_raw(raw["bundle"].data)  # the bundle's record, not its points and images
    assert msg.meta["frame"] == 7 and msg.arrays == {} and not len(messages.unpack_blob(raw["bundle"].data)[1])
    assert decode_raw(raw["plan"].data)[1].meta == messages.decode_message(*sent["plan"]).meta


def test_a_message_that_does_not_decode_is_kept_raw_and_counted(tmp_path):
    items = instant()
    name, enc = next((n, e) for n, e in items if n == "detections")
    bad = [(name, messages.Encoded(enc.header, bytes(enc.payload)[:-8]))] * 3
    rec = record(tmp_path / "bad.mcap", items[:2] + bad)
    assert rec.errors == {"detections: array_size": 3}
    summary = recording_summary(tmp_path / "bad.mcap")
    assert summary["detections"]["messages"] == 3 and "/detections" not in summary


def test_foxglove_channels_decode_with_the_schema_the_file_carries(tmp_path):
    record(tmp_path / "run.mcap", instant())
    got = {}
    for schema, ch, m in read_messages(tmp_path / "run.mcap", ["/detections", "/camera/CAM_FRONT"]):
        got[ch.topic] = decode_foxglove(schema, m.data)
    assert len(got["/detections"].entities) == 3 and got["/camera/CAM_FRONT"].format == "jpeg"


def test_topic_sets():
    assert "sensor/camera/CAM_FRONT" in DEFAULT_TOPICS and "detections/mandatory" in DEFAULT_TOPICS
    assert not any(t.startswith("status/") for t in DEFAULT_TOPICS)
    assert expand_topics(["sensor/camera/*", "plan"])[-1] == "plan" and len(expand_topics(["sensor/camera/*"])) == 6
    with pytest.raises(KeyError):
        expand_topics(["no/such/topic"])


WRITER = """
import sys, time
sys.path.insert(0, sys.argv[2])
from conftest import cfg, instant
from mmbev.record.mcap_writer import McapRecorder
rec = McapRecorder(sys.argv[1], cfg().criticality, chunk_bytes=64 * 1024, flush_every_s=0.05)
items, n = instant(points=500, image_hw=(45, 80)), 0
while True:
    for name, enc in items:
        rec.write(name, enc.header, enc.payload)
        n += 1
    rec.flush()
    print(n, flush=True)
    time.sleep(0.01)
"""


@pytest.mark.slow
def test_a_writer_killed_mid_run_leaves_a_file_readable_up_to_the_crash(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(HERE)], stdout=subprocess.PIPE, text=True)
    flushed = 0
    try:
        deadline = time.monotonic() + 60
        while flushed < 200 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            flushed = int(line)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert flushed >= 200, "the writer did not get going"
    assert not path.read_bytes().endswith(b"\x89MCAP0\r\n")  # cut off: no summary, no footer, no closing magic
    raw = [m for _, ch, m in read_messages(path) if not ch.topic.startswith("/")]
    assert len(raw) >= flushed  # everything flushed before the kill is there, perhaps more
    with open(path, "rb") as f:  # the mcap package's own linear reader gets them too, up to the torn tail
        n = 0
        try:
            for _, ch, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n += not ch.topic.startswith("/")
        except Exception:  # noqa: BLE001 - the torn tail
            pass
    assert n >= flushed
    fox = [decode_foxglove(s, m.data) for s, ch, m in read_messages(path, ["/detections"])]
    assert fox and len(fox[-1].entities) == 3


def test_hostile_bytes_never_stop_a_recording(tmp_path):
    """Every message of an instant with bytes flipped, cut short or swapped onto another topic: each is recorded
    raw, whatever has no Foxglove form is counted, nothing raises."""
    rng = np.random.default_rng(3)
    items = instant(points=200, image_hw=(30, 40))
    hostile = []
    for name, enc in items:
        for _ in range(20):
            header, payload = bytearray(enc.header), bytearray(enc.payload)
            target = header if rng.random() < 0.6 or not payload else payload
            for i in rng.integers(0, len(target), 3):
                target[i] = int(rng.integers(0, 256))
            if rng.random() < 0.2:
                payload = payload[: int(rng.integers(0, len(payload) + 1))]
            hostile.append((name, messages.Encoded(bytes(header), payload)))
        other = items[int(rng.integers(0, len(items)))][1]
        hostile.append((name, other))  # a message of another type on this topic
    rec = record(tmp_path / "hostile.mcap", hostile)
    assert sum(rec.errors.values()) > len(items)  # most were refused, none raised
    raw = recording_summary(tmp_path / "hostile.mcap")
    assert sum(v["messages"] for t, v in raw.items() if not t.startswith("/")) == len(hostile)
