"""One MCAP file per recording: the Foxglove channels (mmbev.record.foxglove, protobuf with their schemas, so a
standard viewer understands them) and every raw project message on its own channel, so nothing is lost.

Raw channels: topic = the project topic ("sensor/lidar/LIDAR_TOP"), message encoding and schema name
"mmbev.<payload type>" (the topic table's payload column), schema encoding RAW_SCHEMA_ENCODING whose data describes
the framing; each message is messages.pack_blob(header, payload): the msgpack header (the Zenoh attachment) and the
payload bytes exactly as they came. A topic recorded without its arrays (HEADER_ONLY: the bundle's images and
points are the sensors' again) keeps the header alone; its channel metadata says so ("arrays": "omitted").

Times: log_time is when the message reached the recorder (wall ns; a dataset conversion uses the sensor stamp),
publish_time the sensor stamp the message shows (its header's "s").

Crash safety: small chunks (CHUNK_BYTES) and a flush (the chunk in progress finished, the stream flushed) at least
every FLUSH_EVERY_S, so a writer killed with SIGKILL leaves a file whose records up to the last flush read back with
the mcap reader (transport.mcap_raw.read_messages reads a file cut off anywhere, summary or not). close() writes the summary.

Bad input never stops a recording: a message its topic's decoder refuses is still recorded raw, counted in
`errors` ({"topic: reason": n}) and logged once per topic and reason; it just has no Foxglove form.
"""
from __future__ import annotations

import collections
import logging
import time
from pathlib import Path
from typing import Optional, Union

from mcap.writer import CompressionType, Writer

from mmbev.record.foxglove import FoxgloveConverter, count_refusal, foxglove_schema
from mmbev.transport import messages, topics
from mmbev.transport.mcap_raw import RAW_SCHEMA_ENCODING, RAW_SCHEMA_TEXT

log = logging.getLogger("mmbev.record")

PROFILE = "mmbev"
CHUNK_BYTES = 256 * 1024
FLUSH_EVERY_S = 0.5
KEPT_RAW = "is kept raw only"  # what the recorder does with a message that has no Foxglove form
HEADER_ONLY = ("bundle",)  # topics whose arrays are not recorded (the meta is)

# The default set of `mmbev record` / `mmbev up --record`: sensors, bundles' metadata, plans, criticality,
# detections and the mandatory set, ground truth and the calibration (the sensor frames).
DEFAULT_TOPICS: tuple = tuple(t.name for t in topics.TOPICS.values()
                              if t.group in ("sensor/camera", "sensor/lidar")) + (
    "sensor/ego", "calibration", "truth", "bundle", "plan", "criticality", "detections", "detections/mandatory")


def expand_topics(names) -> tuple:
    """Project topic names, a family wildcard ("sensor/camera/*") expanded; KeyError for an unknown one."""
    out = []
    for name in names:
        if name.endswith("/*"):
            out += [t.name for t in topics.group_topics(name[:-2])]
        else:
            out.append(topics.topic(name).name)
    return tuple(dict.fromkeys(out))


class McapRecorder:
    """Writes raw project messages and their Foxglove forms into one MCAP file (see the module docstring)."""

    def __init__(self, path: Union[str, Path], criticality_cfg, rig=None, chunk_bytes: int = CHUNK_BYTES,
                 flush_every_s: float = FLUSH_EVERY_S, foxglove: bool = True):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.LZ4)
        self._writer.start(profile=PROFILE, library="mmbev")
        self.converter = FoxgloveConverter(criticality_cfg, rig) if foxglove else None
        self._schemas: dict = {}  # schema name -> id
        self._channels: dict = {}  # topic -> id
        self.flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.counts: collections.Counter = collections.Counter()  # MCAP topic -> messages written
        self.errors: collections.Counter = collections.Counter()
        self.closed = False

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name, encoding, data)
        return self._schemas[name]

    def _channel(self, topic: str, schema_id: int, encoding: str, metadata: Optional[dict] = None) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(topic, encoding, schema_id, metadata or {})
        return self._channels[topic]

    def _raw_channel(self, name: str) -> int:
        payload = topics.topic(name).payload
        schema = self._schema(f"mmbev.{payload}", RAW_SCHEMA_ENCODING, RAW_SCHEMA_TEXT)
        meta = {"payload_type": payload, "key_suffix": name}
        if name in HEADER_ONLY:
            meta["arrays"] = "omitted"
        return self._channel(name, schema, f"mmbev.{payload}", meta)

    def _foxglove_channel(self, topic: str) -> int:
        s = foxglove_schema(topic).get_schema()
        return self._channel(topic, self._schema(s.name, s.encoding, s.data), "protobuf")

    def write(self, name: str, header: bytes, payload, log_time_ns: Optional[int] = None) -> None:
        """Record one project message of topic `name` as it travelled (header = the Zenoh attachment)."""
        if self.closed:
            return
        header = bytes(header)
        try:
            stamp = messages.decode_header(header)["s"]
        except messages.DecodeError as err:
            self._count(name, err)
            stamp = 0
        log_time = int(log_time_ns if log_time_ns is not None else time.time_ns())
        body = payload if name not in HEADER_ONLY else b""
        blob = messages.pack_blob(messages.Encoded(header, bytes(body)))
        self._writer.add_message(self._raw_channel(name), log_time, blob, stamp)
        self.counts[name] += 1
        if self.converter is not None and stamp:
            for c in self.converter.convert_counted(name, header, payload, self.errors, KEPT_RAW):
                self._writer.add_message(self._foxglove_channel(c.topic), log_time, c.message.encode(), int(c.stamp_ns))
                self.counts[c.topic] += 1
        self.maybe_flush()

    def _count(self, name: str, err: Exception) -> None:
        count_refusal(self.errors, name, err, KEPT_RAW)

    def maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_every_s:
            self.flush()

    def flush(self) -> None:
        self._writer.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


_PROTO_CLASSES: dict = {}


def decode_foxglove(schema, data: bytes):
    """A Foxglove channel's message (protobuf) as a google.protobuf message, its class built from the schema the
    file carries (a FileDescriptorSet), so reading needs nothing but the file."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    if schema is None or schema.encoding != "protobuf":
        raise ValueError(f"not a protobuf schema: {getattr(schema, 'name', None)!r}")
    key = (schema.name, schema.data)
    cls = _PROTO_CLASSES.get(key)
    if cls is None:
        pool = descriptor_pool.DescriptorPool()
        for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
            pool.Add(f)
        cls = _PROTO_CLASSES[key] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return cls.FromString(data)
