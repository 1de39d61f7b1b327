"""Process supervision for `mmbev up`: start every service as its own process, restart one that crashes, stop them
all cleanly on Ctrl-C / SIGTERM. Knows nothing of Zenoh; it runs argv lists.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Optional

log = logging.getLogger("mmbev.supervisor")


@dataclass
class Child:
    name: str
    argv: list
    restart: bool = True
    max_restarts: int = 5
    proc: Optional[subprocess.Popen] = None
    restarts: int = 0
    started_at: float = 0.0
    exit_codes: list = field(default_factory=list)


class Supervisor:
    def __init__(self, children: list, env: Optional[dict] = None, log_dir: Optional[str] = None,
                 backoff_s: float = 0.5):
        self.children = {c.name: c for c in children}
        self.env = dict(os.environ if env is None else env)
        self.log_dir = log_dir
        self.backoff_s = backoff_s
        self._stopping = False

    def _spawn(self, c: Child) -> None:
        out = None
        if self.log_dir:
            os.makedirs(self.log_dir, exist_ok=True)
            out = open(os.path.join(self.log_dir, f"{c.name}.log"), "ab")
        c.proc = subprocess.Popen(c.argv, env=self.env, stdout=out or None, stderr=subprocess.STDOUT if out else None,
                                  start_new_session=True)
        c.started_at = time.monotonic()
        log.info("started %s (pid %d)", c.name, c.proc.pid)

    def start(self) -> None:
        for c in self.children.values():
            self._spawn(c)

    def poll(self) -> list:
        """Restart children that exited; returns the names restarted in this call."""
        restarted = []
        for c in self.children.values():
            if self._stopping or c.proc is None or c.proc.poll() is None:
                continue
            code = c.proc.returncode
            c.exit_codes.append(code)
            if code == 0:
                log.info("%s finished (exit 0)", c.name)  # a clean exit is the process's own decision
                c.proc = None
            elif c.restart and c.restarts < c.max_restarts:
                log.warning("%s exited with %s; restarting (%d/%d)", c.name, code, c.restarts + 1, c.max_restarts)
                c.restarts += 1
                time.sleep(self.backoff_s)
                self._spawn(c)
                restarted.append(c.name)
            else:
                log.error("%s exited with %s; not restarting", c.name, code)
                c.proc = None
        return restarted

    def alive(self) -> dict:
        return {n: (c.proc is not None and c.proc.poll() is None) for n, c in self.children.items()}

    def memory_bytes(self) -> dict:
        """{child: (rss, pss)} of each running child now (Linux /proc). RSS counts shared pages (the Zenoh
        shared-memory pools, libraries) in every process that maps them; PSS splits them among their users, so
        the PSS of all children adds up to the memory the mesh really holds."""
        out = {}
        for n, c in self.children.items():
            if c.proc is None or c.proc.poll() is not None:
                continue
            fields = {}
            try:
                with open(f"/proc/{c.proc.pid}/smaps_rollup") as f:
                    for line in f:
                        key, _, rest = line.partition(":")
                        if key in ("Rss", "Pss"):
                            fields[key] = int(rest.split()[0]) * 1024
            except OSError:
                pass
            out[n] = (fields.get("Rss", 0), fields.get("Pss", 0))
        return out

    def rss_bytes(self) -> dict:
        return {n: rss for n, (rss, _) in self.memory_bytes().items()}

    def pid(self, name: str) -> Optional[int]:
        c = self.children[name]
        return c.proc.pid if c.proc is not None else None

    def stop(self, timeout_s: float = 5.0) -> dict:
        """SIGTERM every child, then SIGKILL what is left after timeout_s. Returns exit codes."""
        self._stopping = True
        for c in self.children.values():
            if c.proc is not None and c.proc.poll() is None:
                try:
                    c.proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout_s
        codes = {}
        for c in self.children.values():
            if c.proc is None:
                continue
            try:
                codes[c.name] = c.proc.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("%s did not stop within %.1fs; killing", c.name, timeout_s)
                c.proc.kill()
                codes[c.name] = c.proc.wait()
        return codes


def python_argv(*args: str) -> list:
    return [sys.executable, "-m", "mmbev.cli", *args]
