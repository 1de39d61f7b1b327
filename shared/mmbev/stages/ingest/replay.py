"""The live timeline of a recorded source (services/ingest streams it): every message of the source in stamp
order, with the wall-clock instant of its exposure at the replay rate, looped when asked.

Stamps stay the sensors' own (so ego motion, velocities and sample tokens are the source's); the exposure instant
is what every later stage measures end-to-end latency from.

A world rendered as it plays (a sim scene not cached yet) can fall behind its clock when the machine is busy. Then
the clock slips instead of the messages being late: a message rendered after its exposure instant moves the rest
of the timeline later by the difference (slipped_s counts it), so end-to-end latency measures the mesh, not the
renderer, and the run reports how far below real time the world played.

A later pass of a loop is stamped one scene span plus one LiDAR period after the previous one, so clocks stay
monotonic while the world restarts.
"""
from __future__ import annotations

import time
from typing import Optional, Callable, Iterator

from mmbev.core.sensors import shifted
from mmbev.transport import topics


class Replay:
    def __init__(self, source, duration_s: float = 0.0, loop: int = 1, rate: float = 1.0,
                 decode_images: bool = False, clock: Callable[[], int] = time.time_ns, lead_ns: int = 200_000_000,
                 slip_tolerance_ns: int = 20_000_000):
        if rate <= 0:
            raise ValueError(f"the replay rate must be positive, got {rate}")
        if loop < 0:
            raise ValueError(f"loop must be 0 (until stopped) or a number of passes, got {loop}")
        # a sim source is already cut to its duration (its world renders exactly that span)
        self.source, self.loop, self.rate = source, loop, rate
        self.duration_s = 0.0 if getattr(source, "kind", None) == "sim" else duration_s
        self.decode_images, self.clock, self.lead_ns = decode_images, clock, lead_ns
        self.slip_tolerance_ns = slip_tolerance_ns
        self.passes = 0
        self.slipped_ns = 0  # how far the clock slipped behind a source rendering slower than real time
        self.after_ns: Optional[int] = None  # start_after(): every stamp comes after this one

    def start_after(self, stamp_ns: Optional[int], margin_ns: int = 1_000_000_000) -> None:
        """Stamp the replay after `stamp_ns` (+ margin): a restarted ingest joining a mesh that has seen later
        stamps (the newest detections) carries on its timeline instead of going back to the scene's start, which
        every stage would drop as out of order."""
        self.after_ns = None if stamp_ns is None else int(stamp_ns) + int(margin_ns)

    @property
    def slipped_s(self) -> float:
        return self.slipped_ns / 1e9

    @property
    def status(self) -> dict:
        """What ingest's status record says of the replay: the clock slip, and the recorded messages a recording
        source skipped ({"topic: reason": n}, mcap_source), when there were any."""
        errors = dict(getattr(self.source, "errors", None) or {})
        return {"clock_slip_s": self.slipped_s, **({"source_errors": errors} if errors else {})}

    @staticmethod
    def add_arguments(p) -> None:
        """The replay's command-line options (`mmbev service ingest`)."""
        from mmbev.config.schema import schema_default
        p.add_argument("--source", default="sim:urban", help="sim:SCENARIO | nuscenes:DIR | mcap:RUN.mcap")
        p.add_argument("--seed", type=int, default=schema_default("sim.seed"))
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
        s0 = t0 = last = None
        offset = 0
        while self.loop == 0 or self.passes < self.loop:
            first = None
            for raw, extra in self.source.messages(decode_images=self.decode_images):
                first = raw.stamp_ns if first is None else first
                if self.duration_s > 0 and raw.stamp_ns - first > self.duration_s * 1e9:
                    break
                if s0 is None and self.after_ns is not None and raw.stamp_ns + offset <= self.after_ns:
                    offset = self.after_ns - raw.stamp_ns  # the first message of this process: after the mesh's newest
                msg = shifted(raw, offset)
                if s0 is None:
                    s0, t0 = msg.stamp_ns, self.clock() + self.lead_ns
                last = msg.stamp_ns
                exposure = t0 + int((msg.stamp_ns - s0) / self.rate)
                if getattr(self.source, "streaming", False):
                    behind = self.clock() - exposure
                    if behind > self.slip_tolerance_ns:  # rendered after its instant: the clock slips
                        t0 += behind
                        exposure += behind
                        self.slipped_ns += behind
                yield msg, exposure, extra
            self.passes += 1
            if first is None or last is None:
                return  # an empty source: nothing to loop
            offset = last + 100_000_000 - first  # the next pass starts one LiDAR period after this one ended
