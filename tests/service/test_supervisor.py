import sys
import time

import pytest

from mmbev.stages.ingest.sources import parse_source
from mmbev.mesh.supervisor import Child, Supervisor


def _py(code):
    return [sys.executable, "-c", code]


def test_crashed_child_restarts_clean_exit_does_not_and_stop_terminates():
    sup = Supervisor([Child("crasher", _py("import sys; sys.exit(3)"), max_restarts=2),
                      Child("finisher", _py("pass")),
                      Child("sleeper", _py("import time; time.sleep(60)"))], backoff_s=0.05)
    sup.start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and (sup.children["crasher"].restarts < 2 or sup.alive()["crasher"]):
        sup.poll()
        time.sleep(0.05)
    sup.poll()
    assert sup.children["crasher"].restarts == 2 and sup.children["crasher"].exit_codes[-1] == 3
    assert sup.children["finisher"].restarts == 0 and sup.children["finisher"].exit_codes == [0]
    assert sup.alive()["sleeper"] and sup.rss_bytes()["sleeper"] > 0 and sup.memory_bytes()["sleeper"][1] > 0
    t0 = time.monotonic()
    codes = sup.stop(timeout_s=5)
    assert codes["sleeper"] != 0 and time.monotonic() - t0 < 5


def test_child_ignoring_sigterm_is_killed():
    sup = Supervisor([Child("stubborn", _py("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                                            "print('ready', flush=True); time.sleep(60)"))])
    sup.start()
    time.sleep(1.0)
    assert sup.stop(timeout_s=1.0)["stubborn"] == -9


@pytest.mark.parametrize("spec", ["urban", "sim:", "kitti:/data", ""])
def test_bad_source_spec_is_a_clear_error(spec):
    with pytest.raises(ValueError, match="source must be"):
        parse_source(spec)


def test_a_configuration_error_is_fatal_with_its_message_not_restarted(tmp_path):
    bad = "import sys; print('mmbev service control: control.token_file: the token is too short', file=sys.stderr);" \
          " sys.exit(2)"
    sup = Supervisor([Child("control", _py(bad)), Child("sleeper", _py("import time; time.sleep(60)"))],
                     log_dir=str(tmp_path), backoff_s=0.05)
    sup.start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and sup.fatal is None:
        sup.poll()
        time.sleep(0.05)
    assert sup.fatal == "control: mmbev service control: control.token_file: the token is too short"
    assert sup.children["control"].restarts == 0 and sup.children["control"].exit_codes == [2]
    sup.stop(timeout_s=5)


def test_the_restart_budget_recovers_after_its_window():
    crasher = Child("crasher", _py("import sys; sys.exit(3)"), max_restarts=2, restart_window_s=1.5)
    sup = Supervisor([crasher], backoff_s=0.05)
    sup.start()

    def settle(until):
        while time.monotonic() < until:
            sup.poll()
            time.sleep(0.05)

    settle(time.monotonic() + 1.0)  # two restarts, then out of budget: it stays down
    assert crasher.restarts == 2 and crasher.proc is None
    assert not crasher.may_restart(time.monotonic())
    time.sleep(1.6)  # the window has passed: the old restarts no longer count
    assert crasher.may_restart(time.monotonic())
    sup.stop(timeout_s=5)
