"""The live view (mmbev.record.view): the recorder's Foxglove channels served by foxglove-sdk's WebSocket server,
read by a client speaking the Foxglove WebSocket protocol (subprotocol foxglove.sdk.v1, the successor of
foxglove.websocket.v1): serverInfo, the advertised channels with their protobuf schemas, a subscription, and binary
message data frames decoded with those schemas."""
import base64
import json
import struct
import time
from types import SimpleNamespace

import cv2
import numpy as np
from websockets.sync import client as ws_client

from mmbev.record.mcap_writer import decode_foxglove
from mmbev.record.view import VIEW_TOPICS, FoxgloveServerSink

from conftest import T0, cfg, instant

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30 speaks this one only (it refuses "foxglove.websocket.v1")
MESSAGE_DATA = 0x01  # binary opcode of a server message data frame
WANTED = ("/detections", "/camera/CAM_FRONT")


def _feed(sink, items):
    for name, enc in items:
        sink.write(name, enc.header, enc.payload)


def _recv(ws, deadline):
    try:
        return ws.recv(timeout=max(deadline - time.monotonic(), 0.01))
    except TimeoutError:
        return None


def test_a_client_gets_server_info_channels_and_decodes_a_scene_update_and_an_image():
    items = [(n, e) for n, e in instant() if n in VIEW_TOPICS]
    with FoxgloveServerSink(cfg().criticality, port=0) as sink:
        assert sink.port > 0 and sink.url == f"ws://127.0.0.1:{sink.port}"
        with ws_client.connect(sink.url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=10) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            deadline = time.monotonic() + 20
            info = json.loads(_recv(ws, deadline))
            assert info["op"] == "serverInfo" and info["name"] == "mmbev"
            channels, subscribed, got = {}, {}, {}
            _feed(sink, items)  # no subscription yet: these reach no client
            next_feed = time.monotonic() + 0.2
            while len(got) < len(WANTED) and time.monotonic() < deadline:
                if time.monotonic() >= next_feed:  # the mesh goes on: the same instant again, now subscribed
                    _feed(sink, items)
                    next_feed = time.monotonic() + 0.2
                frame = _recv(ws, min(deadline, next_feed))
                if frame is None:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        channels.update({c["id"]: c for c in msg["channels"]})
                        subs = [{"id": 100 + len(subscribed) + i, "channelId": cid}
                                for i, (cid, c) in enumerate(sorted(channels.items()))
                                if c["topic"] in WANTED and cid not in subscribed.values()]
                        if subs:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                            subscribed.update({s["id"]: s["channelId"] for s in subs})
                    continue
                assert frame[0] == MESSAGE_DATA
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                c = channels[subscribed[sub_id]]
                assert c["encoding"] == "protobuf" and c["schemaEncoding"] == "protobuf" and log_time > 0
                schema = SimpleNamespace(name=c["schemaName"], encoding=c["schemaEncoding"],
                                         data=base64.b64decode(c["schema"]))
                got.setdefault(c["topic"], (c["schemaName"], decode_foxglove(schema, frame[13:])))
        advertised = sorted(c["topic"] for c in channels.values())
        assert set(got) == set(WANTED), f"nothing arrived on {set(WANTED) - set(got)}; advertised {advertised}"
        # every Foxglove topic of the viewed project topics is advertised (declared before the client came)
        assert {c["topic"] for c in channels.values()} >= {"/tf", "/lidar/LIDAR_TOP", "/truth", "/plan",
                                                           "/detections", "/detections/mandatory"}

    schema_name, scene = got["/detections"]
    assert schema_name == "foxglove.SceneUpdate"
    assert len(scene.entities) == 3 and all(e.frame_id == "ego" for e in scene.entities)
    assert {len(e.cubes) for e in scene.entities} == {1}
    assert scene.entities[0].timestamp.seconds * 10**9 + scene.entities[0].timestamp.nanos == T0
    schema_name, img = got["/camera/CAM_FRONT"]
    assert schema_name == "foxglove.CompressedImage" and img.format == "jpeg" and img.frame_id == "CAM_FRONT"
    decoded = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (90, 160, 3)


def test_bad_input_is_counted_not_raised_and_the_server_stops():
    with FoxgloveServerSink(cfg().criticality, port=0) as sink:
        sink.write("detections", b"not a header", b"")
        sink.write("sensor/camera/CAM_FRONT", b"\x80", b"\x00" * 7)
        good = dict(instant())["detections"]
        sink.write("detections", good.header, good.payload)
    assert sum(sink.errors.values()) == 2 and all(k.split(":")[0] in ("detections", "sensor/camera/CAM_FRONT")
                                                  for k in sink.errors)
    assert sink.counts["detections"] == 2 and sink.counts["/detections"] == 1
    sink.write("detections", good.header, good.payload)  # after close: ignored
    assert sink.counts["/detections"] == 1
