"""The threading policy (issue 22, item 1): BLAS on one thread inside parallel work, every
core inside one big factorisation; in this process and inside a real Dask LocalCluster
worker (threadpoolctl's view of the loaded BLAS, not a mock)."""

import os
import subprocess
import sys

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from pipeline.cli import main
from pipeline.distributed import cluster_client
from stages.threads import BLAS_ENV, apply_policy, blas_on_all_cores, blas_single, blas_threads, cores


def _worker_state():
    """What a Dask task sees in its worker: the BLAS thread counts and the environment."""
    import numpy  # noqa: F401  (loads BLAS in the worker, if the plugin's setup did not)
    from threadpoolctl import threadpool_info as info

    return ([lib["num_threads"] for lib in info() if lib["user_api"] == "blas"],
            {name: os.environ.get(name) for name in BLAS_ENV})


@pytest.fixture
def default_blas(monkeypatch):
    """BLAS at its default (every core) with no BLAS variable set; restored afterwards."""
    for name in BLAS_ENV:
        monkeypatch.delenv(name, raising=False)
    with threadpool_limits(limits=cores(), user_api="blas"):
        yield


def test_policy_in_process(default_blas):
    assert np.linalg.norm(np.eye(3)) > 0  # numpy's BLAS is loaded
    assert blas_threads() == [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    assert blas_threads() and all(n == cores() for n in blas_threads())
    apply_policy()
    assert blas_threads() and all(n == 1 for n in blas_threads())
    assert all(os.environ[name] == "1" for name in BLAS_ENV)
    with blas_on_all_cores():
        assert all(n == cores() for n in blas_threads())
        with blas_single():
            assert all(n == 1 for n in blas_threads())
        assert all(n == cores() for n in blas_threads())
    assert all(n == 1 for n in blas_threads())


def test_cli_entry_applies_policy(default_blas, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert all(n == cores() for n in blas_threads())  # no subcommand ran: no policy yet
    assert main(["status", str(tmp_path / "missing.yaml")]) == 1  # runs, fails on its config
    assert "cannot read config file" in capsys.readouterr().err
    assert blas_threads() and all(n == 1 for n in blas_threads())


@pytest.mark.skipif(cores() < 2, reason="BLAS defaults to 1 thread on one core: nothing to limit")
def test_policy_in_dask_worker(default_blas):
    # the worker starts from this process's environment with no BLAS variable: without the
    # plugin, its OpenBLAS would run one thread per core
    with cluster_client(None, None, workers=1, threads_per_worker=1) as client:
        (threads, env), = client.run(_worker_state).values()
        assert threads and all(n == 1 for n in threads)
        assert env == {name: "1" for name in BLAS_ENV}
        assert client.submit(_worker_state, pure=False).result()[0] == threads


@pytest.mark.skipif(cores() < 2, reason="BLAS defaults to 1 thread on one core: nothing to limit")
def test_policy_before_numpy_loads(default_blas):
    # the command line applies the policy before numpy (and so BLAS) is imported: the
    # environment must then hold BLAS at one thread when it loads, in a fresh interpreter
    script = ("import sys; from stages.threads import apply_policy, blas_threads; "
              "assert 'numpy' not in sys.modules; {} import numpy; print(blas_threads())")
    # (OMP_NUM_THREADS too: OpenBLAS reads it when its own variable is unset, and a
    # LocalCluster leaves it at 1 in this process)
    env = {k: v for k, v in os.environ.items() if k not in BLAS_ENV + ("OMP_NUM_THREADS",)}
    run = [sys.executable, "-c"]
    assert subprocess.run(run + [script.format("")], env=env, capture_output=True, text=True,
                          check=True).stdout.strip() != "[1]"  # without the policy: every core
    out = subprocess.run(run + [script.format("apply_policy();")], env=env, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out.startswith("[") and set(out.strip("[]").split(", ")) == {"1"}
