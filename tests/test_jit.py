"""Kernels compiled once, before the workers (issue 12 item 2), and workers deaf to Ctrl-C."""

import json
import logging
import signal

import numba
import pytest
from distributed import Client

from pipeline.distributed import _workers_on_this_machine, local_cluster
from pipeline.jit import BackgroundWarmUp, compile_notice, warm_up, warm_up_fit
from stages.fit import FitParams


@pytest.fixture(scope="module")
def client():
    with local_cluster(workers=1) as cluster, Client(cluster) as c:
        yield c


def test_a_compile_states_the_time_measured_last_time_or_none(caplog, tmp_path):
    """Issue 20: the notice said "about 150 s" whatever the machine."""
    record = tmp_path / "compile-times.json"

    def cold_twice():
        @numba.njit(cache=False)
        def twice(x):
            return 2 * x
        return twice

    first = cold_twice()
    with caplog.at_level(logging.DEBUG, logger="pipeline.jit"):
        cold = warm_up("test", lambda: first(1.5), record=record)
    messages = [r.getMessage() for r in caplog.records if r.levelno >= logging.INFO]
    assert cold.compiled >= 1 and len(messages) == 2
    assert messages[0].startswith("compiling test kernels (once per machine); later runs")
    assert messages[1].startswith("compiled test kernels in ")
    kept = json.loads(record.read_text())["test"]
    assert kept["seconds"] == pytest.approx(cold.seconds, abs=0.05) and kept["functions"] == cold.compiled
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger="pipeline.jit"):
        warm = warm_up("test", lambda: first(2.5), record=record)
    assert warm.compiled == 0
    assert not [r for r in caplog.records if r.levelno >= logging.INFO]  # warm: nothing to say
    second = cold_twice()  # compiled again (a changed source, say): last time's measurement
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="pipeline.jit"):
        warm_up("test", lambda: second(1.5), record=record)
    assert caplog.records[0].getMessage().startswith(
        f"compiling test kernels (once per machine; {kept['seconds']:.0f} s on this machine last "
        f"time ({kept['date']}))")


def test_a_run_announces_compiles_outside_warm_ups_once_and_their_total(caplog, tmp_path):
    @numba.njit(cache=False)
    def plus(x):
        return x + 1

    @numba.njit(cache=False)
    def minus(x):
        return x - 1

    with caplog.at_level(logging.INFO, logger="pipeline.jit"), compile_notice():
        warm_up("inner", lambda: plus(1.0), record=tmp_path / "t.json")  # announces itself, once
        minus(1.0)
        minus(2)  # a second signature: compiled, not announced again
    messages = [r.getMessage() for r in caplog.records]
    assert [m.split()[:2] for m in messages] == [["compiling", "inner"], ["compiled", "inner"],
                                                 ["compiling", "numba"], ["numba", "compiled"]]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="pipeline.jit"), compile_notice():
        minus(3.0)  # compiled before: nothing to say
    assert not caplog.records


def test_workers_load_the_fit_kernels_from_the_parents_cache(client):
    warm_up_fit(FitParams())  # compiles into numba's cache if this machine never did
    in_worker = client.submit(warm_up_fit, FitParams(kernels=7), pure=False).result()
    assert in_worker.compiled == 0


def test_workers_never_receive_sigint(client):
    blocked = client.run(signal.pthread_sigmask, signal.SIG_BLOCK, [])
    assert blocked and all(signal.SIGINT in mask for mask in blocked.values())
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])  # here: restored


@pytest.mark.parametrize("address, local", [(None, True), ("tcp://127.0.0.1:8786", True),
                                            ("localhost:8786", True), ("tcp://10.9.8.7:8786", False)])
def test_warm_up_only_for_workers_on_this_machine(address, local):
    assert _workers_on_this_machine(None, address) is local


def test_background_warm_up_compiles_in_a_child_and_is_waited_for():
    """The child loads (or compiles) the fit kernels; wait() returns once it is done."""
    with BackgroundWarmUp(FitParams(kernels=4)) as background:
        background.wait()
        assert background._proc.returncode == 0
        background.wait()  # a second wait is a no-op


def test_a_failing_background_warm_up_is_reported_not_fatal(caplog):
    background = BackgroundWarmUp(FitParams())
    background._args[3] = '{"kernels": 0}'  # FitParams refuses it in the child
    with caplog.at_level(logging.WARNING), background:
        background.wait()
    assert "background compile of the fit kernels failed" in caplog.text
