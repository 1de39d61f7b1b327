"""The synthetic world as a live source: rendered ahead of the sensor clock in worker processes, in stamp order,
while the same messages are written into the scene cache for later runs.

The message sequence is the one NuScenesReader.stream gives for the world's export, so a first (streamed) run and
a repeat (cached) run publish the same kinds of message at the same stamps (whole microseconds, as nuScenes keeps
them): per sensor event its ego state at that
stamp (the world's true one; the reader fits it from the poses), then the sweep or image; after each keyframe sweep
the sample's ground truth with its sample token. Images travel as JPEG, encoded by the worker that drew them.

Workers are spawned (not forked: the caller may already hold a Zenoh session) and get the caller's World, built
once and pickled (it is deterministic, so any worker renders any event). render_ahead_s bounds how far the rendering runs ahead of the
consumer. Pure of transport: services/ingest publishes what this yields.
"""
from __future__ import annotations

import logging
import multiprocessing
import queue
import shutil
import threading
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Iterator, Optional

import cv2

from mmbev.core import tokens
from mmbev.core.sensors import LIDAR, shifted
from mmbev.nuscenes_io.writer import DEFAULT_JPEG_QUALITY
from mmbev.sim.world import EGO

log = logging.getLogger("mmbev.ingest.world")

_WORLD = None  # the worker's own World
_JPEG_QUALITY = DEFAULT_JPEG_QUALITY


def _init_worker(world_pickle: bytes, jpeg_quality: int, nice: int = 0) -> None:
    """A render worker: one core (the pool is the parallelism), the caller's world (built once, pickled), its nice
    level, and the compiled kernels loaded (or compiled, the first time on a machine) by rendering one camera frame
    and one sweep now, before the stream needs them."""
    global _WORLD, _JPEG_QUALITY
    import os
    import pickle
    if nice > 0:
        try:
            os.nice(nice)
        except OSError:
            pass
    cv2.setNumThreads(1)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except ImportError:
        pass
    _WORLD = pickle.loads(world_pickle)
    _JPEG_QUALITY = jpeg_quality
    events = _WORLD.schedule()
    for stamp, channel in (next(e for e in events if e[1] == LIDAR), next(e for e in events if e[1].startswith("CAM"))):
        _WORLD.lidar_sweep(stamp) if channel == LIDAR else _WORLD.camera_frame(channel, stamp)


def _render(stamp_ns: int, channel: str):
    """One sensor event: (LidarSweep, GroundTruth) or (CameraFrame with .jpeg and no image, None)."""
    if channel == LIDAR:  # the truth of keyframes only: nuScenes annotates samples, and so does the cache
        return _WORLD.lidar_sweep(stamp_ns, truth=_WORLD._key_lookup.get((LIDAR, int(stamp_ns))) is not None)
    frame = _WORLD.camera_frame(channel, stamp_ns)
    ok, buf = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, int(_JPEG_QUALITY)])
    if not ok:
        raise RuntimeError(f"could not JPEG-encode {channel} at {stamp_ns}")
    frame.jpeg, frame.image = buf.tobytes(), None
    return frame, None


class _Deferred:
    """A future computed in this process when its result is asked for."""

    def __init__(self, fn, args):
        self.fn, self.args = fn, args

    def result(self):
        return self.fn(*self.args)

    def cancel(self) -> bool:
        return True


class _Inline:
    """The pool's interface, rendering in this process when a result is asked for (render_workers 0)."""

    def submit(self, fn, *args) -> _Deferred:
        return _Deferred(fn, args)

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


class _CacheWriter:
    """Writes the streamed messages into a temporary export in a thread; commit() renames it into the cache."""

    def __init__(self, world, duration_s: float, final: Path, jpeg_quality: int):
        from mmbev.nuscenes_io import cache
        self.final, self.cache = final, cache
        self.tmp = cache.new_partial(final)
        self.q: queue.Queue = queue.Queue(maxsize=4096)
        self.error: Optional[BaseException] = None
        self.rig, self.scene = world.rendered_rig(), world.scene
        self.description = (f"mmbev synthetic scenario {world.scenario_name}, seed {world.seed}, {duration_s:g} s "
                            f"(live source, {world.sim.image_width}x{world.sim.image_height})")
        self.jpeg_quality = jpeg_quality
        self.thread = threading.Thread(target=self._run, name="cache-writer", daemon=True)
        self.thread.start()

    def _messages(self):
        while True:
            msg = self.q.get()
            if msg is None:
                return
            if msg is _ABORT:
                raise _Aborted()
            yield msg

    def _run(self) -> None:
        from mmbev.nuscenes_io.writer import write_nuscenes
        try:
            write_nuscenes(self._messages(), self.rig, self.tmp, scene=self.scene, description=self.description,
                           jpeg_quality=self.jpeg_quality, overwrite=True)
        except BaseException as err:  # noqa: BLE001 - reported by commit()
            self.error = err

    def put(self, msg) -> None:
        if self.error is None:
            self.q.put(msg)

    def commit(self) -> Optional[Path]:
        self.q.put(None)
        self.thread.join()
        if self.error is not None:
            if not isinstance(self.error, _Aborted):
                log.warning("the scene cache was not written (%s); the next run renders the scene again", self.error)
            shutil.rmtree(self.tmp, ignore_errors=True)
            return None
        try:
            return self.cache.commit_partial(self.tmp, self.final)
        except OSError as err:
            log.warning("could not move the rendered scene into the cache (%s)", err)
            shutil.rmtree(self.tmp, ignore_errors=True)
            return None

    def abort(self) -> None:
        self.q.put(_ABORT)
        self.thread.join(timeout=30)
        shutil.rmtree(self.tmp, ignore_errors=True)


class _Aborted(Exception):
    pass


_ABORT = object()


def built_world(scenario: str, seed: int, sim, duration_s: float, pickle_path: Optional[Path] = None):
    """World(scenario, seed, sim) with its schedule for duration_s, kept pickled at pickle_path (when given): the
    scene layout and the agents' joint simulation take seconds (tens while a mesh starts beside it), and `mmbev up`
    and its ingest both need the same world."""
    import os
    import pickle
    import tempfile
    from mmbev.sim import World
    if pickle_path is not None and pickle_path.is_file():
        try:
            world = pickle.loads(pickle_path.read_bytes())
            world.schedule(duration_s)
            return world
        except Exception as err:  # noqa: BLE001 - a stale or torn file: build afresh
            log.warning("could not load the built world %s (%s): building it", pickle_path, err)
    world = World(scenario, seed, sim=sim)
    world.schedule(duration_s)
    if pickle_path is not None:
        try:
            pickle_path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{pickle_path.name}.", dir=pickle_path.parent)
            with os.fdopen(fd, "wb") as f:
                pickle.dump(world, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, pickle_path)
        except OSError as err:
            log.warning("could not keep the built world in %s (%s)", pickle_path, err)
    return world


class LiveWorld:
    """The world's messages in stamp order, rendered ahead by `workers` processes; stream() tees them into the
    scene cache at `cache_final` (when given) and commits it when the whole duration has been streamed."""

    def __init__(self, scenario: str, seed: int, duration_s: float, sim, workers: int = 2,
                 ahead_s: float = 3.0, cache_final: Optional[Path] = None, jpeg_quality: int = DEFAULT_JPEG_QUALITY,
                 nice: int = 0):
        if workers < 0:
            raise ValueError(f"render workers must be >= 0, got {workers}")
        self.world = built_world(scenario, seed, sim, duration_s,
                                 None if cache_final is None else cache_final.with_name(cache_final.name + ".world"))
        self.scenario, self.seed, self.duration_s, self.sim = scenario, int(seed), float(duration_s), sim
        self.workers, self.ahead_ns = int(workers), int(ahead_s * 1e9)
        self.cache_final, self.jpeg_quality, self.nice = cache_final, jpeg_quality, int(nice)
        self.rig = self.world.rendered_rig()
        self.scene = self.world.scene
        self.events = [(t, ch) for t, ch in self.world.schedule(self.duration_s) if ch != EGO]
        self._pool = None
        self._prefetched: deque = deque()  # (stamp, channel, future) submitted by start()
        self.committed: Optional[Path] = None

    def _ensure_pool(self):
        if self._pool is None:
            import pickle
            blob = pickle.dumps(self.world, protocol=pickle.HIGHEST_PROTOCOL)
            if self.workers == 0:
                _init_worker(blob, self.jpeg_quality)  # in this process: its priority is the caller's
                self._pool = _Inline()
            else:
                self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_init_worker, initargs=(blob, self.jpeg_quality,
                                                                                     self.nice))
        return self._pool

    def start(self) -> "LiveWorld":
        """Start the workers now and have them render the first render_ahead_s of the scene while the caller gets
        ready (the mesh's stages load their models meanwhile); stream() picks those frames up."""
        pool = self._ensure_pool()
        if self.workers and not self._prefetched:
            first = self.events[0][0] if self.events else 0
            for stamp, channel in self.events:
                if stamp - first > self.ahead_ns:
                    break
                self._prefetched.append((stamp, channel, pool.submit(_render, stamp, channel)))
        return self

    def stream(self, write_cache: bool = True) -> Iterator[tuple]:
        """(message, extra) in stamp order; extra holds a keyframe sweep's sample_token."""
        pool = self._ensure_pool()
        writer = None
        if write_cache and self.cache_final is not None and not self.cache_final.is_dir():
            writer = _CacheWriter(self.world, self.duration_s, self.cache_final, self.jpeg_quality)
        pending, self._prefetched = self._prefetched, deque()
        nxt = len(pending)
        finished = False
        try:
            emitted_ego = set()
            while pending or nxt < len(self.events):
                head = pending[0][0] if pending else self.events[nxt][0]
                while nxt < len(self.events) and (not pending or self.events[nxt][0] - head <= self.ahead_ns):
                    stamp, channel = self.events[nxt]
                    pending.append((stamp, channel, pool.submit(_render, stamp, channel)))
                    nxt += 1
                stamp, channel, fut = pending.popleft()
                msg, truth = fut.result()
                out = []
                if stamp not in emitted_ego:
                    emitted_ego.add(stamp)
                    out.append((self.world.ego_state(stamp), {}))
                extra = {}
                if channel == LIDAR and msg.is_key_frame and msg.sample_index is not None:
                    extra["sample_token"] = truth.sample_token or tokens.sample_token(self.scene, msg.sample_index)
                out.append((msg, extra))
                if truth is not None and truth.sample_index is not None:
                    out.append((truth, {}))
                for m, ex in out:
                    m = shifted(m, -(stamp % 1000))  # to the microsecond, as the export (and its replay) keeps it
                    if writer is not None:
                        writer.put(m)
                    yield m, ex
            finished = True
        finally:
            for _, _, fut in pending:
                fut.cancel()
            if writer is not None:
                if finished:
                    self.committed = writer.commit()
                    if self.committed:
                        log.info("the streamed scene is cached in %s", self.committed)
                else:
                    writer.abort()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
