"""Long work is never silent: off a terminal, Progress prints plain periodic lines (what, how far, how fast)."""
import io

from mmbev.core.progress import Progress


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_plain_lines_every_period_and_a_final_one(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr("mmbev.core.progress.time.monotonic", clock)
    out = io.StringIO()  # not a TTY: no bar, lines
    with Progress("rendering urban seed 7", total=30.0, unit="s", every_s=5.0, stream=out) as bar:
        for k in range(1, 13):
            clock.t = k * 1.0
            bar.update_to(k * 2.5)
        bar.set_postfix({"loss": "0.25"})
    lines = out.getvalue().strip().splitlines()
    assert len(lines) == 3  # at 5 s, at 10 s, and the closing figure
    assert lines[0].startswith("rendering urban seed 7: 12.5/30 s (42%), 2.50 s/s, 7 s left")
    assert lines[-1].endswith("[loss 0.25]") and "30/30 s (100%)" in lines[-1]


def test_quick_work_prints_nothing():
    out = io.StringIO()
    with Progress("tiny", total=3, stream=out) as bar:
        bar.update(3)
    assert out.getvalue() == ""
