"""Subprocesses for the service tests: stdout lines collected by a thread, so every wait is bounded."""
from __future__ import annotations

import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


class Proc:
    """`python ARGS` in the repository root; wait_line() for a line starting with a prefix, stop() with SIGTERM."""

    def __init__(self, args, env):
        self.popen = subprocess.Popen([sys.executable, *args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.popen.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_line(self, prefix: str, timeout: float, anywhere: bool = False) -> str:
        """The first line starting with `prefix` (with `anywhere`: containing it, e.g. after a log time stamp)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            self.seen.append(line)
            if line.startswith(prefix) or (anywhere and prefix in line):
                return line
        raise AssertionError(f"no line starting {prefix!r} within {timeout} s; output so far: {self.seen[-20:]}")

    def drain(self) -> list:
        while True:
            try:
                self.seen.append(self.lines.get_nowait())
            except queue.Empty:
                return self.seen

    def stop(self, timeout: float = 5.0, strict: bool = True) -> int:
        """SIGTERM, then the exit code. A process still running after `timeout` is killed; with `strict` that is
        an AssertionError, else its (negative) code is returned."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            code = self.popen.wait(timeout=5)
            if strict:
                raise AssertionError(f"process {self.popen.args} ignored SIGTERM for {timeout} s")
            return code


def shmem_kb() -> int:
    """This process's resident shared memory (RssShmem, kB): the zenoh SHM pools it maps and has touched."""
    import pytest
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssShmem:"):
                return int(line.split()[1])
    pytest.skip("no RssShmem in /proc/self/status")
