"""The live view: the recorder's Foxglove channels (mmbev.record.foxglove: the same converter, topics and schemas)
served while the mesh runs through foxglove-sdk's WebSocket server, so the Foxglove app connected to
ws://127.0.0.1:8765 shows the scene. `mmbev view` feeds one from a mesh it joins (mmbev.record.live.LiveRecorder with
this sink in place of the MCAP file); `mmbev up --view` runs that inside the run.

The server is bound to loopback unless told otherwise (it has no authentication). It has its own foxglove Context, so
nothing else a process logs through the SDK's global context reaches it. A message with no Foxglove form is counted
in `errors` (foxglove.count_refusal), never raised. The sensor frames (ego -> each sensor, from the calibration) are
sent again every RIG_EVERY_S: the server keeps no latest value, and a viewer that connects late would have none.
"""
from __future__ import annotations

import collections
import time
from typing import Optional

from mmbev.record.foxglove import FOXGLOVE_TF, FoxgloveConverter, foxglove_schema, foxglove_topic, rig_transforms
from mmbev.record.mcap_writer import DEFAULT_TOPICS, expand_topics

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
NOT_SHOWN = "is not shown"  # what the view does with a message that has no Foxglove form
RIG_EVERY_S = 2.0
# the recorder's default topics that have a Foxglove form, and the criticality record the boxes are coloured by
VIEW_TOPICS: tuple = tuple(n for n in DEFAULT_TOPICS if foxglove_topic(n) is not None or n == "criticality")


class FoxgloveServerSink:
    """Converts project messages and logs them on a foxglove-sdk WebSocket server at host:port (port 0: a free one,
    see .port). The sink LiveRecorder feeds: write(), maybe_flush(), close(), counts, errors, describe()."""

    def __init__(self, criticality_cfg, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, rig=None,
                 name: str = "mmbev", rig_every_s: float = RIG_EVERY_S, names=VIEW_TOPICS):
        import foxglove
        self._foxglove = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.host = host
        self._port = self.server.port  # the bound one (port 0 asks for a free one); kept for after stop()
        self.converter = FoxgloveConverter(criticality_cfg, rig)
        self._channels: dict = {}  # Foxglove topic -> foxglove.Channel
        self.counts: collections.Counter = collections.Counter()  # project topic / Foxglove topic -> messages
        self.errors: collections.Counter = collections.Counter()
        self.rig_every_s = rig_every_s
        self._last_rig = time.monotonic()
        self.closed = False
        # Every channel the project topics `names` convert to is declared now, before any client connects: a client
        # learns them with its connection (and a viewer lists them before data flows). A channel declared later is
        # advertised to connected clients as it appears, and a subscription sent right after that advertisement
        # was seen refused as "unknown channel" (foxglove-sdk 0.30.3).
        for n in expand_topics(names):
            if foxglove_topic(n) is not None:
                self.channel(foxglove_topic(n))

    @property
    def port(self) -> int:
        return self._port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def channel(self, topic: str):
        """The server's channel of a Foxglove topic: protobuf with the schema the recorder writes into its files."""
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._foxglove.Channel(
                topic, schema=foxglove_schema(topic).get_schema(), message_encoding="protobuf", context=self.context)
        return ch

    def write(self, name: str, header: bytes, payload, log_time_ns: Optional[int] = None) -> None:
        """Show one project message of topic `name` as it travelled (header = the Zenoh attachment)."""
        if self.closed:
            return
        self.counts[name] += 1
        log_time = int(log_time_ns if log_time_ns is not None else time.time_ns())
        for c in self.converter.convert_counted(name, bytes(header), payload, self.errors, NOT_SHOWN):
            self.channel(c.topic).log(c.message.encode(), log_time=log_time)
            self.counts[c.topic] += 1

    def maybe_flush(self) -> None:
        """The sensor frames again every rig_every_s (for a viewer that connected after the calibration came)."""
        if self.closed or self.converter.rig is None or time.monotonic() - self._last_rig < self.rig_every_s:
            return
        self._last_rig = time.monotonic()
        ego = self.converter.ego
        stamp = ego.stamp_ns if ego is not None else time.time_ns()
        for tf in rig_transforms(self.converter.rig, stamp):
            self.channel(FOXGLOVE_TF).log(tf.encode(), log_time=time.time_ns())

    def describe(self) -> dict:
        return {"url": self.url}

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for ch in self._channels.values():
            ch.close()
        self.server.stop()

    def __enter__(self) -> "FoxgloveServerSink":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()
