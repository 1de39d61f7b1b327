"""Zenoh transport of mm-bev.

- topics.py    the topic table (keys, payload types, rates, QoS) — pure
- messages.py  the wire format (msgpack header + raw arrays) and typed codecs — pure
- runtime.py   sessions, Node (publishers, subscribers, latest-value queryables, liveliness) — the only zenoh import
- router.py    the rendezvous router of a one-host (workstation) layout, or the Orin's (two hosts)
- acl.py       the Orin router's access-control policy, from the topic table (`python -m mmbev.transport.acl`)
- bench.py     one-hop latency benchmark (`python -m mmbev.transport.bench`)

Importing this package does not import zenoh; import `mmbev.transport.runtime` for that.
"""
