"""The live timeline of a recorded source (services/ingest streams it): every message of the source in stamp
order, with the wall-clock instant of its exposure at the replay rate, looped when asked.

Stamps stay the sensors' own (so ego motion, velocities and sample tokens are the source's); the exposure instant
is what every later stage measures end-to-end latency from. A later pass of a loop is stamped one scene span plus
one LiDAR period after the previous one, so clocks stay monotonic while the world restarts.
"""
from __future__ import annotations

import time
from typing import Callable, Iterator

from mmbev.core.sensors import LidarSweep, shifted
from mmbev.transport import topics


class Replay:
    def __init__(self, source, duration_s: float = 0.0, loop: int = 1, rate: float = 1.0,
                 decode_images: bool = False, clock: Callable[[], int] = time.time_ns, lead_ns: int = 200_000_000):
        if rate <= 0:
            raise ValueError(f"the replay rate must be positive, got {rate}")
        if loop < 0:
            raise ValueError(f"loop must be 0 (until stopped) or a number of passes, got {loop}")
        self.source, self.duration_s, self.loop, self.rate = source, duration_s, loop, rate
        self.decode_images, self.clock, self.lead_ns = decode_images, clock, lead_ns
        self.passes = 0

    @staticmethod
    def add_arguments(p) -> None:
        """The replay's command-line options (`mmbev service ingest`)."""
        p.add_argument("--source", default="sim:urban", help="sim:SCENARIO | nuscenes:DIR")
        p.add_argument("--seed", type=int, default=7)
        p.add_argument("--duration", type=float, default=0.0, help="seconds of source time; 0 = until the source ends")
        p.add_argument("--rate", type=float, default=1.0, help="replay speed factor (2 = twice real time)")
        p.add_argument("--wait-for", default=",".join(s for s in topics.SERVICES if s not in ("ingest", "control")),
                       help="comma-separated services to wait for before streaming (default: every pipeline stage, so "
                            "the first seconds of a scene are not lost while a stage still loads its model)")
        p.add_argument("--wait-timeout-s", type=float, default=180.0,
                       help="stream anyway after this long, with a warning naming who is missing")
        p.add_argument("--loop", type=int, default=1,
                       help="play the source this many times, 0 = until stopped; each pass is stamped one scene span "
                            "(plus one LiDAR period) after the last, so clocks stay monotonic and the world restarts")
        p.add_argument("--linger-s", type=float, default=1.0,
                       help="stay up this long after the source ends (its data stays readable; `mmbev up` stops it)")

    def __iter__(self) -> Iterator[tuple]:
        """(message, exposure wall ns, extra meta) in stamp order; keyframe sweeps carry their sample_token."""
        reader = self.source.reader
        scenes = [self.source.scene] if self.source.scene else reader.scenes
        s0 = t0 = last = None
        offset = 0
        while self.loop == 0 or self.passes < self.loop:
            first, over = None, False
            for scene in scenes:
                tokens = reader.sample_tokens(scene)
                for raw in reader.stream(scene, decode_images=self.decode_images):
                    first = raw.stamp_ns if first is None else first
                    if self.duration_s > 0 and raw.stamp_ns - first > self.duration_s * 1e9:
                        over = True
                        break
                    msg = shifted(raw, offset)
                    if s0 is None:
                        s0, t0 = msg.stamp_ns, self.clock() + self.lead_ns
                    last = msg.stamp_ns
                    extra = {}
                    if isinstance(msg, LidarSweep) and msg.is_key_frame and msg.sample_index is not None \
                            and msg.sample_index < len(tokens):
                        extra["sample_token"] = tokens[msg.sample_index]
                    yield msg, t0 + int((msg.stamp_ns - s0) / self.rate), extra
                if over:
                    break
            self.passes += 1
            if first is None or last is None:
                return  # an empty source: nothing to loop
            offset = last + 100_000_000 - first  # the next pass starts one LiDAR period after this one ended
