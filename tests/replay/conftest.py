"""tests/replay: the harness reuses tests/service/service_procs.py (subprocesses with bounded waits)."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
