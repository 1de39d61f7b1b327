"""Progress of long work: a tqdm bar on a terminal, plain periodic lines elsewhere (logs, CI, `mmbev up`'s
children), so nothing long runs in silence.

    with Progress("render urban-7", total=30.0, unit="s") as bar:
        bar.update_to(12.5)
"""
from __future__ import annotations

import sys
import time
from typing import Optional, TextIO


class Progress:
    def __init__(self, desc: str, total: Optional[float], unit: str = "it", every_s: float = 5.0,
                 stream: Optional[TextIO] = None, bar: Optional[bool] = None):
        self.desc, self.total, self.unit, self.every_s = desc, total, unit, every_s
        self.stream = stream or sys.stderr
        self.done = 0.0
        self.postfix = ""
        self.started = time.monotonic()
        self._last_line = self.started
        use_bar = bar if bar is not None else bool(getattr(self.stream, "isatty", lambda: False)())
        self._tqdm = None
        if use_bar:
            try:
                from tqdm import tqdm
                self._tqdm = tqdm(total=total, desc=desc, unit=unit, file=self.stream, dynamic_ncols=True)
            except ImportError:
                self._tqdm = None

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update_to(self, done: float) -> None:
        done = float(done)
        if self._tqdm is not None:
            self._tqdm.update(done - self.done)
            self.done = done
            return
        self.done = done
        now = time.monotonic()
        if now - self._last_line >= self.every_s:
            self._last_line = now
            self._line(now)

    def set_total(self, total: Optional[float]) -> None:
        """The total once known (e.g. a scenario's own duration)."""
        self.total = total
        if self._tqdm is not None and self._tqdm.total != total:
            self._tqdm.total = total
            self._tqdm.refresh()

    def update(self, n: float = 1.0) -> None:
        self.update_to(self.done + n)

    def set_postfix(self, values: dict) -> None:
        """Figures shown after the bar (or at the end of the periodic line): losses, rates."""
        self.postfix = ", ".join(f"{k} {v}" for k, v in values.items())
        if self._tqdm is not None:
            self._tqdm.set_postfix(values, refresh=False)

    def line(self) -> str:
        """The plain status line: what, how far, how fast, how long to go."""
        el = max(time.monotonic() - self.started, 1e-9)
        rate = self.done / el
        if self.total:
            left = (self.total - self.done) / rate if rate > 0 else float("inf")
            eta = f", {left:.0f} s left" if left != float("inf") else ""
            line = (f"{self.desc}: {self.done:.4g}/{self.total:.4g} {self.unit} ({100 * self.done / self.total:.0f}%), "
                    f"{rate:.2f} {self.unit}/s{eta}")
        else:
            line = f"{self.desc}: {self.done:.4g} {self.unit}, {rate:.2f} {self.unit}/s"
        return f"{line} [{self.postfix}]" if self.postfix else line

    def _line(self, now: float) -> None:
        print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self._tqdm is not None:
            self._tqdm.close()
            self._tqdm = None
        elif self.done > 0 and time.monotonic() - self.started >= self.every_s:
            self._line(time.monotonic())  # the final figure, when lines were printed at all
