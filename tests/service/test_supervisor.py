import os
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


def test_a_child_that_ignores_sigterm_writes_where_it_hangs_to_its_log_before_it_is_killed(tmp_path):
    """`mmbev service` registers faulthandler for STACK_SIGNAL, as this child does: stop() asks for the stacks."""
    code = ("import faulthandler, signal, time\n"
            "from mmbev.mesh.supervisor import STACK_SIGNAL\n"
            "faulthandler.register(STACK_SIGNAL, all_threads=True)\n"
            "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "def stuck_in_a_forward_pass():\n"
            "    time.sleep(60)\n"
            "stuck_in_a_forward_pass()\n")
    sup = Supervisor([Child("stubborn", _py(code), dumps_stacks=True)], log_dir=str(tmp_path))
    sup.start()
    time.sleep(1.5)
    assert sup.stop(timeout_s=1.0)["stubborn"] == -9
    logged = (tmp_path / "stubborn.log").read_text()
    assert "stuck_in_a_forward_pass" in logged and "thread" in logged.lower(), logged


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


STANDBY_CHILD = """
import os, signal, sys, time
log = sys.argv[1]
def note(what):
    with open(log, "a") as f:
        f.write(f"{os.getpid()} {what}\\n")
if "--standby" in sys.argv:
    woken = []
    signal.signal(signal.SIGUSR1, lambda *_: woken.append(1))
    note("standby")
    while not woken:
        time.sleep(0.02)
note("running")
time.sleep(60)
"""


def test_a_hot_spare_takes_over_a_crashed_child_and_a_new_spare_follows(tmp_path):
    log = tmp_path / "events.txt"
    log.touch()
    c = Child("stage", [sys.executable, "-c", STANDBY_CHILD, str(log)], standby=True)
    sup = Supervisor([c, Child("plain", _py("import time; time.sleep(60)"))], backoff_s=0.05, spare_delay_s=0.0,
                     spare_stagger_s=0.0)
    sup.start()

    def wait(pred, what):
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not pred():
            sup.poll()
            time.sleep(0.05)
        assert pred(), what

    def lines():
        return [ln.split() for ln in log.read_text().splitlines()]
    try:
        first = c.proc.pid
        wait(lambda: c.spare is not None and [str(c.spare.pid), "standby"] in lines(), "a spare starts and waits")
        spare = c.spare.pid
        assert [str(spare), "running"] not in lines()  # it waits off duty
        assert "stage.standby" in sup.memory_bytes()
        c.proc.kill()  # a crash: the spare takes over, no new cold start
        wait(lambda: c.proc is not None and c.proc.pid == spare, "the spare becomes the child")
        wait(lambda: [str(spare), "running"] in lines(), "the spare runs once it took over")
        assert c.restarts == 1 and c.takeovers == 1 and sup.children["plain"].restarts == 0
        wait(lambda: c.spare is not None and c.spare.pid not in (first, spare), "a new spare follows")
        assert sup.restart("stage", "a stall") and c.proc.pid not in (first, spare) and c.takeovers == 2
    finally:
        spares = [c.spare] if c.spare is not None else []
        sup.stop(timeout_s=5)
    assert all(p.poll() is not None for p in spares), "a waiting spare must stop with the supervisor"


READY_CHILD = """
import os, sys, time
if "--standby" in sys.argv:
    time.sleep(float(sys.argv[1]))  # loading its model
    open(os.path.join(os.environ["MMBEV_STANDBY_READY_DIR"], f"{os.getpid()}.ready"), "w").close()
end, x = time.time() + (3.0 if "--standby" not in sys.argv else 0.0), 0
while time.time() < end:
    x += 1  # some CPU to meter
time.sleep(60)
"""


def test_spares_load_before_the_source_and_each_process_cpu_is_metered(tmp_path):
    """mmbev up starts every hot spare before the source plays and waits until each says it is loaded
    (detectors.standby writes <ready_dir>/<pid>.ready): processes.warm_spares; the run's CpuMeter reads each
    process's CPU from /proc."""
    from mmbev.mesh.meters import CpuMeter
    from mmbev.mesh.run import warm_spares
    c = Child("stage", [sys.executable, "-c", READY_CHILD, "0.6"], standby=True)
    sup = Supervisor([c], backoff_s=0.05, spare_delay_s=3600.0)
    sup.start()
    meter = CpuMeter(sup, period_s=0.0)
    try:
        assert warm_spares(sup, timeout_s=30.0) == []  # long before spare_delay_s: started at once, then loaded
        assert c.spare is not None and c.spare.poll() is None and sup.spares_pending() == []
        meter.poll()
        t0 = time.time_ns()
        time.sleep(0.5)
        meter.poll()
        cores = meter.cores(t0, time.time_ns())
        assert cores["stage"] > 0.05 and "stage.standby" in cores
        assert cores["stage.standby"] < cores["stage"]
    finally:
        sup.stop(timeout_s=5)
    assert not os.path.exists(sup.ready_dir)
