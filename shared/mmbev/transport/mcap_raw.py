"""The raw project channels of an MCAP recording (record.mcap_writer writes them): their framing and reading.

A raw channel's topic is the project topic ("sensor/lidar/LIDAR_TOP"), its schema encoding RAW_SCHEMA_ENCODING and
each message messages.pack_blob(header, payload): the msgpack header (the Zenoh attachment) and the payload bytes
exactly as they came. Reading is sequential and survives a file cut off anywhere (a writer killed mid-record).
Whoever replays or inspects a recording reads it here: the ingest's mcap source, the render, the replay tests.

Pure: the mcap package and mmbev.transport.messages; no zenoh.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterator, Union

from mcap.records import Channel, Message as McapMessage, Schema as McapSchema
from mcap.stream_reader import StreamReader

from mmbev.transport import messages

log = logging.getLogger("mmbev.record")

RAW_SCHEMA_ENCODING = "mmbev-blob"
RAW_SCHEMA_TEXT = (f"mm-bev message, schema version {messages.SCHEMA_VERSION}: b'MMBV', u32 little-endian header "
                   "length, msgpack header (the Zenoh attachment), payload (raw array bytes in header order). "
                   "mmbev.transport.messages.unpack_blob + decode_message read it.").encode()

def read_messages(path: Union[str, Path], topics_wanted=None) -> Iterator[tuple]:
    """(schema or None, channel, message) of every message of an MCAP file in file order, read sequentially: a file
    cut off anywhere (a writer killed mid-record) yields everything before the cut-off record and stops there."""
    wanted = None if topics_wanted is None else set(topics_wanted)
    schemas, channels = {}, {}
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 - the torn tail of a killed writer: EndOfFile, a short struct,
                # an LZ4 frame cut short (lz4's own error types); whatever it is, the file ends there
                log.debug("%s: read up to a torn record (%s: %s)", path, type(err).__name__, err)
                return
            if isinstance(record, McapSchema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, McapMessage):
                ch = channels.get(record.channel_id)
                if ch is None or (wanted is not None and ch.topic not in wanted):
                    continue
                yield schemas.get(ch.schema_id), ch, record


def recording_summary(path: Union[str, Path]) -> dict:
    """{topic: {"schema": name, "encoding": message encoding, "messages": n}} of a (possibly cut-off) recording."""
    out: dict = {}
    for schema, ch, _ in read_messages(path):
        entry = out.setdefault(ch.topic, {"schema": schema.name if schema else "", "encoding": ch.message_encoding,
                                          "messages": 0})
        entry["messages"] += 1
    return out


def decode_raw(data: bytes):
    """A raw channel's message -> (header dict, messages.Message); a message recorded without its arrays
    (HEADER_ONLY) comes back with none. DecodeError when it is not one."""
    header, payload = messages.unpack_blob(data)
    h = messages.decode_header(header)
    if h["a"] and not len(payload):
        return h, messages.Message(h["t"], h["s"], h["f"], {}, h["m"], h["p"], h["e"], h["ok"])
    return h, messages.decode_message(header, payload)
