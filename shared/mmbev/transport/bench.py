"""One-hop latency between two processes: `python -m mmbev.transport.bench [--rounds 50]`.

A ping-pong over Zenoh between this process and an echo subprocess (two peers on loopback, the echo listening on
a free port), for a 4.32 MB payload (one raw 1600x900x3 image) and a 700 KB payload (a LiDAR sweep), with shared
memory on and off (`transport/shared_memory/enabled`). One hop = round trip / 2. Beside it: numpy's memcpy of the
same bytes, the floor any copy-based transport pays. Prints a Markdown table of medians and p95s.
"""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time

import numpy as np
import zenoh

from mmbev.transport.runtime import zenoh_config

PAYLOADS = (("image 1600x900x3", 1600 * 900 * 3), ("sweep 35000x5 f32", 700_000))
PING, PONG = "mmbev/bench/ping", "mmbev/bench/pong"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(shm: bool, listen=None, connect=None):
    return zenoh_config("workstation", listen=listen or ["tcp/127.0.0.1:0"], connect=connect or [],
                        shared_memory=shm)


def echo(endpoint: str, shm: bool) -> int:
    """Echo every ping back as a pong, resending the received buffer (no Python-side copy)."""
    with zenoh.open(_config(shm, listen=[endpoint])) as session:
        pong = session.declare_publisher(PONG, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        sub = session.declare_subscriber(PING, zenoh.handlers.FifoChannel(4))
        print("ready", flush=True)
        for sample in sub.handler:
            if len(sample.payload) == 1:  # the stop byte
                break
            pong.put(sample.payload)
    return 0


def _measure(session, pub, sub, size: int, rounds: int) -> np.ndarray:
    data = bytearray(np.random.default_rng(0).integers(0, 255, size, dtype=np.uint8).tobytes())
    for _ in range(5):  # warm-up: allocations, SHM pool, route setup
        pub.put(data)
        sub.handler.recv()
    hops = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        pub.put(data)
        reply = sub.handler.recv()
        hops.append((time.perf_counter() - t0) / 2)
        if len(reply.payload) != size:
            raise RuntimeError(f"echo returned {len(reply.payload)} bytes, sent {size}")
    return np.array(hops) * 1e3


def _memcpy_ms(size: int, rounds: int) -> np.ndarray:
    src = np.random.default_rng(1).integers(0, 255, size, dtype=np.uint8)
    dst = np.empty_like(src)
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        times.append(time.perf_counter() - t0)
    return np.array(times) * 1e3


def run_pair(shm: bool, rounds: int) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    child = subprocess.Popen([sys.executable, "-m", "mmbev.transport.bench", "--echo", endpoint,
                              "--shm", "1" if shm else "0"], stdout=subprocess.PIPE, text=True)
    try:
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError("echo process did not start")
        results = {}
        with zenoh.open(_config(shm, connect=[endpoint])) as session:
            pub = session.declare_publisher(PING, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            sub = session.declare_subscriber(PONG, zenoh.handlers.FifoChannel(4))
            deadline = time.monotonic() + 15
            while sub.try_recv() is None:  # wait until the echo's subscription is known here
                if time.monotonic() > deadline:
                    raise RuntimeError("no pong within 15 s")
                pub.put(b"hi")
                time.sleep(0.05)
            time.sleep(0.1)
            while sub.try_recv() is not None:
                pass
            for label, size in PAYLOADS:
                results[label] = _measure(session, pub, sub, size, rounds)
            pub.put(b"\0")
        child.wait(timeout=10)
        return results
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mmbev.transport.bench", description=__doc__)
    parser.add_argument("--rounds", type=int, default=50)
    parser.add_argument("--echo", help=argparse.SUPPRESS)
    parser.add_argument("--shm", default="1", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        return echo(args.echo, args.shm == "1")
    if args.rounds < 5:
        parser.error("--rounds must be >= 5")
    sys.setswitchinterval(0.0005)
    table = {shm: run_pair(shm, args.rounds) for shm in (False, True)}
    print(f"One hop (ping-pong / 2), {args.rounds} rounds, zenoh-python 1.10.2"
          " peers on loopback\n")
    print("| payload | bytes | transport | median ms | p95 ms | numpy memcpy median ms |")
    print("|---|---:|---|---:|---:|---:|")
    for label, size in PAYLOADS:
        copy = _memcpy_ms(size, args.rounds)
        for shm in (False, True):
            hops = table[shm][label]
            print(f"| {label} | {size} | {'SHM' if shm else 'TCP'} | {np.median(hops):.3f} | "
                  f"{np.percentile(hops, 95):.3f} | {np.median(copy):.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
