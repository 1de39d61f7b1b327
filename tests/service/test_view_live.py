"""`mmbev view` as a real process on loopback: a router, the viewer joining it, this test process publishing
detections and a camera frame over Zenoh, and a Foxglove WebSocket client (subprotocol foxglove.sdk.v1) that
subscribes and decodes a SceneUpdate and a CompressedImage. SIGTERM ends the viewer with its summary."""
from __future__ import annotations

import base64
import json
import os
import struct
import time
from types import SimpleNamespace

import numpy as np
from websockets.sync import client as ws_client

from mmbev.core.geometry import yaw_to_quat
from mmbev.core.sensors import Box3D, CameraFrame, EgoPose
from mmbev.mesh.processes import free_port
from mmbev.record.mcap_writer import decode_foxglove
from mmbev.transport import messages, topics
from mmbev.transport.messages import Detections
from mmbev.transport.runtime import Node
from service_procs import Proc

T0 = 1_700_000_000_000_000_000
WANTED = {"/detections": "foxglove.SceneUpdate", "/camera/CAM_FRONT": "foxglove.CompressedImage"}


def _encoded():
    pose = EgoPose(T0, np.array([10.0, 5.0, 0.0]), yaw_to_quat(0.3))
    box = Box3D("car", np.array([18.0, 5.5, 0.8]), np.array([1.9, 4.5, 1.6]), 0.3, np.zeros(2), score=0.9)
    det = messages.encode_detections(Detections(T0, [box], "global", {
        "frame": 1, "exposure_wall_ns": T0, "t": [10.0, 5.0, 0.0], "q": [float(v) for v in yaw_to_quat(0.3)]}))
    img = np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    cam = messages.encode_camera_frame(CameraFrame("CAM_FRONT", T0, img, pose), "jpeg")
    return {"detections": det, "sensor/camera/CAM_FRONT": cam}


def test_the_viewer_serves_a_running_mesh_to_a_foxglove_client(tmp_path, monkeypatch):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, MMBEV_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1")
    monkeypatch.setenv("MMBEV_ZENOH_CONNECT", endpoint)
    procs = []
    try:
        router = Proc(["-m", "mmbev.transport.router", "--listen", endpoint], env)
        procs.append(router)
        router.wait_line("mmbev router listening", 15)
        ws_port = free_port()
        viewer = Proc(["-m", "mmbev.cli", "view", "--port", str(ws_port), "--connect", endpoint,
                       "--topics", "detections", "sensor/camera/CAM_FRONT"], env)
        procs.append(viewer)
        url = viewer.wait_line("mmbev view: serving on", 30).split()[4]
        assert url == f"ws://127.0.0.1:{ws_port}"
        encoded = _encoded()
        got, channels = {}, {}
        with Node("control", handle_signals=False) as node, \
                ws_client.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None, open_timeout=10) as ws:
            pubs = {name: node.publisher(topics.topic(name)) for name in encoded}
            assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
            deadline, next_put, subscribed = time.monotonic() + 30, 0.0, {}
            while len(got) < len(WANTED) and time.monotonic() < deadline:
                if time.monotonic() >= next_put:  # discovery through the router takes a moment: keep publishing
                    for name, enc in encoded.items():
                        pubs[name].put_encoded(enc)
                    next_put = time.monotonic() + 0.25
                try:
                    frame = ws.recv(timeout=0.1)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        for c in msg["channels"]:
                            channels[c["id"]] = c
                            if c["topic"] in WANTED and c["id"] not in subscribed.values():
                                sub_id = len(subscribed) + 1
                                subscribed[sub_id] = c["id"]
                                ws.send(json.dumps({"op": "subscribe",
                                                    "subscriptions": [{"id": sub_id, "channelId": c["id"]}]}))
                    continue
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                c = channels[subscribed[sub_id]]
                schema = SimpleNamespace(name=c["schemaName"], encoding=c["schemaEncoding"],
                                         data=base64.b64decode(c["schema"]))
                got.setdefault(c["topic"], (c["schemaName"], decode_foxglove(schema, frame[13:])))
        assert set(got) == set(WANTED), (f"nothing arrived on {set(WANTED) - set(got)} within 30 s; viewer said "
                                         f"{viewer.drain()[-10:]}")
        assert {t: s for t, (s, _) in got.items()} == WANTED
        scene, img = got["/detections"][1], got["/camera/CAM_FRONT"][1]
        assert len(scene.entities) == 1 and scene.entities[0].frame_id == "ego"
        assert img.format == "jpeg" and img.frame_id == "CAM_FRONT" and len(img.data) > 100
        assert viewer.stop(10) == 0
        summary = json.loads("\n".join(viewer.drain()[viewer.seen.index("{"):]))
        assert summary["url"] == url and summary["messages"]["/detections"] >= 1 and summary["failed"] is None
    finally:
        for p in reversed(procs):
            if p.popen.poll() is None:
                p.popen.kill()
                p.popen.wait(timeout=5)
