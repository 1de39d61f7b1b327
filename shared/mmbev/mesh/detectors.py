"""The detector a model stage runs, loaded once: at the start (load_detector: what the config asks for, then what
still runs here, each fallback logged), or by a hot spare before it takes over (standby)."""
from __future__ import annotations

import logging
import os
import threading
from typing import Optional

from mmbev.config.schema import Config
from mmbev.mesh.resources import can_return_to, renice

log = logging.getLogger("mmbev.service")


# What a standby preloads (mmbev.mesh.supervisor: hot spares): the detector each model stage runs.
def standby_model(cfg: Config, service: str) -> Optional[str]:
    if cfg.detector.kind != "learned":
        return None
    if service in ("camera_encoder", "lidar_encoder", "fusion_head"):
        return cfg.detector.model
    if service == "mandatory_lane" and cfg.lane.enabled:
        return cfg.lane.model
    return None


_preloaded: dict = {}  # (service, model) -> the Detector a standby loaded before it took over


def standby(service: str, cfg: Config, poll_s: float = 0.5) -> bool:
    """A hot spare's start: load what the service needs (its detector, warmed up), then wait, off the network (no
    session, no liveliness, no metrics port), until the supervisor sends SIGUSR1 to make it the running process.
    Python handlers (not a blocked sigwait): torch's threads must never take the signal's default action.
    False: told to stop (SIGTERM / SIGINT) or orphaned before that."""
    model = standby_model(cfg, service)
    base = os.getpriority(os.PRIO_PROCESS, 0)
    reniced = can_return_to(base) and renice(19)  # load at the lowest priority: the running mesh comes first
    if model is not None:
        _preloaded[(service, model)] = load_detector(cfg, service, model)
    woken = threading.Event()
    got = {}

    def on_signal(signum, _frame):
        got["signal"] = signum
        woken.set()
    import signal as _signal
    old = {s: _signal.signal(s, on_signal) for s in (_signal.SIGUSR1, _signal.SIGTERM, _signal.SIGINT)}
    parent = os.getppid()
    log.info("%s: standby ready (%s), waiting to take over", service, model or "no model")
    ready_dir = os.environ.get("MMBEV_STANDBY_READY_DIR")
    if ready_dir:  # the supervisor holds the source until every spare is loaded (Supervisor.spares_pending)
        try:
            with open(os.path.join(ready_dir, f"{os.getpid()}.ready"), "w"):
                pass
        except OSError as err:
            log.warning("%s: could not mark the standby ready in %s: %s", service, ready_dir, err)
    while not woken.wait(poll_s):
        if os.getppid() != parent:  # the supervisor is gone: nobody will ever wake this spare
            return False
    for s, h in old.items():
        _signal.signal(s, h)
    if got.get("signal") == _signal.SIGUSR1:
        if reniced:
            renice(base)
        log.info("%s: standby taking over", service)
        return True
    return False


def load_detector(cfg: Config, service: str, model: Optional[str] = None):
    """The learned detector this service runs (mmbev.model.detector.Detector), or None for the classical path: when the
    config asks for it (detector.kind = classical) or when the weights cannot be loaded, which is logged with the
    reason — the mesh keeps running on the classical proposer rather than not at all."""
    dc = cfg.detector
    if dc.kind == "classical":
        log.info("%s: classical detector (voxel proposer + camera IPM), as configured", service)
        return None
    from mmbev.model.detector import Detector
    from mmbev.model.weights import WeightsError
    model = model or dc.model
    if (service, model) in _preloaded:  # a standby that took over: loaded and warmed up already
        return _preloaded.pop((service, model))
    path = os.path.join(dc.weights_dir, f"{model}.pt") if dc.weights_dir else None
    from mmbev.model.backends import BackendError
    # what the config asks for, then what still runs when that cannot here (each fallback logged with its reason):
    # PyTorch instead of an unavailable backend, the CPU instead of a missing CUDA device
    tries = [dict(device=dc.device, precision=dc.precision, backend=dc.backend)]
    if dc.backend != "torch":
        tries.append(dict(tries[-1], backend="torch", precision="auto" if dc.precision == "int8" else dc.precision))
    if dc.device not in ("auto", "cpu"):
        tries.append(dict(tries[-1], device="cpu", precision="fp32"))
    try:
        for k, place in enumerate(tries):
            try:
                det = Detector(model, path, threads=dc.threads, engine_dir=dc.engine_dir,
                               gpu_memory_fraction=dc.gpu_memory_fraction, **place)
                break
            except BackendError as err:
                if k == len(tries) - 1:
                    raise
                log.error("%s: %s; trying %s", service, err, tries[k + 1])
        log.info("%s: detector %s", service, det.describe())
    except (WeightsError, OSError, ValueError, RuntimeError) as err:
        log.error("%s: cannot load the learned %s detector (%s); falling back to the classical one",
                  service, model, err)
        return None
    from mmbev.core.sensors import load_rig
    det.warm_up(load_rig() if service == "camera_encoder" else None)
    log.info("%s: learned %s detector (%s)", service, model, path or "shipped weights")
    return det
