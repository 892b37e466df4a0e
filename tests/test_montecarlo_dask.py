"""Studies on a Dask cluster (``poscon montecarlo --executor``, ``poscon._executor``): a real
``LocalCluster`` of worker processes gives the local executor's files byte for byte, for a study
and a sweep under faults; the runs go in chunks, fed to the progress callback as they complete;
every way of pointing at no usable cluster is exit 2 naming ``--executor``, nothing written."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
from distributed import Client, LocalCluster

import poscon
from poscon import _executor
from poscon.coordinator.cli import main as cli

PLAN = ('[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.3\n'
        '\n[[fault]]\nkind = "gilbert"\nlinks = [[1, 2]]\np_enter = 0.1\np_exit = 0.5\n')
RUNS = 24
"""Runs of the study: 2 workers get 3 runs per job (``chunk_size``), 8 jobs."""
STEPS = 60


def _cluster(workers: int, **worker_options) -> LocalCluster:
    # the scheduler serves HTTP even without a dashboard, on 8787 unless told: a free port instead
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                        **worker_options)


def _url(address: str) -> str:
    return address.replace("tcp://", "dask://", 1)


@pytest.fixture(scope="module")
def cluster() -> Iterator[LocalCluster]:
    """Two worker processes (not threads), torn down after the module."""
    with _cluster(2) as c:
        yield c


@pytest.fixture(scope="module")
def plan(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("plan") / "plan.toml"
    path.write_text(PLAN, encoding="utf-8")
    return path


def _files(out: Path, figure: str) -> tuple[bytes, bytes]:
    return (out / "montecarlo.json").read_bytes(), (out / figure).read_bytes()


def test_the_cluster_has_two_worker_processes(cluster):
    with Client(cluster.scheduler_address, set_as_default=False) as client:
        pids = client.run(lambda: __import__("os").getpid())
    assert len(set(pids.values())) == 2 and psutil.Process().pid not in pids.values()


def test_a_study_under_faults_is_the_local_one_byte_for_byte(cluster, plan, tmp_path, capsys):
    argv = ["montecarlo", "paper-repaired", "--runs", str(RUNS), "--seed", "4", "--steps", str(STEPS),
            "--faults", str(plan)]
    assert cli([*argv, "--workers", "1", "--out", str(tmp_path / "local")]) == 0  # = --workers 2 (test_api_montecarlo)
    local_table = capsys.readouterr().out
    assert cli([*argv, "--executor", _url(cluster.scheduler_address), "--out", str(tmp_path / "dask")]) == 0
    dask_table = capsys.readouterr().out
    assert _files(tmp_path / "dask", "montecarlo.png") == _files(tmp_path / "local", "montecarlo.png")
    assert dask_table.replace("dask", "local") == local_table
    data = json.loads((tmp_path / "dask" / "montecarlo.json").read_text())
    assert data["runs"] == RUNS and len(data["min_state_per_run"]) == RUNS


def test_a_sweep_is_the_local_one_byte_for_byte(cluster, plan, tmp_path, capsys):
    argv = ["montecarlo", "paper-repaired", "--runs", "6", "--seed", "1", "--steps", "80", "--faults", str(plan),
            "--sweep", "p=0:0.6:0.3"]
    assert cli([*argv, "--workers", "1", "--out", str(tmp_path / "local")]) == 0
    assert cli([*argv, "--executor", _url(cluster.scheduler_address), "--out", str(tmp_path / "dask")]) == 0
    capsys.readouterr()
    assert _files(tmp_path / "dask", "montecarlo-sweep.png") == _files(tmp_path / "local", "montecarlo-sweep.png")
    points = json.loads((tmp_path / "dask" / "montecarlo.json").read_text())["sweep"]["points"]
    assert [p["value"] for p in points] == [0.0, 0.3, 0.6]


def test_runs_go_in_chunks_and_progress_follows_the_chunks(cluster, plan):
    seen: list[tuple[int, int]] = []
    r = poscon.montecarlo("paper-repaired", RUNS, seed=4, steps=STEPS, faults=plan,
                          executor=_url(cluster.scheduler_address), progress=lambda d, t: seen.append((d, t)))
    size = _executor.chunk_size(RUNS, 2)
    assert size == 3  # not one job per run: 8 jobs of 3 runs on 2 workers
    assert seen == [(size * (i + 1), RUNS) for i in range(RUNS // size)]
    assert r.runs == RUNS  # its values: the byte-for-byte test above


@pytest.mark.parametrize("total,slots,size", [(24, 2, 3), (10, 2, 1), (1, 8, 1), (100_000, 2, _executor.CHUNK_MAX),
                                              (1000, 16, 15)])
def test_chunk_size(total, slots, size):
    assert _executor.chunk_size(total, slots) == size


def test_jobs_that_complete_out_of_order_land_in_job_order(cluster):
    from poscon import _montecarlo

    sc = poscon.load("paper-repaired")
    d = poscon.design(sc)
    slow = _montecarlo._runs(_montecarlo._fixed(sc, 5000), d, [0, 1, 2, 3], 5000, 4, bounds=False)
    fast = _montecarlo._runs(_montecarlo._fixed(sc, 10), d, list(range(4, 34)), 10, 1, bounds=False)
    jobs = slow + fast  # the first job is 2000 times the work of any other
    seen: list[int] = []
    parts = _executor.run(_executor.parse(_url(cluster.scheduler_address)), _montecarlo._chunk, 34,
                          lambda size: jobs, progress=lambda done, total: seen.append(done))
    assert seen[0] == 1 and seen[-1] == 34  # the other worker's short jobs completed before the long one
    assert parts == [_montecarlo._chunk(job) for job in jobs]


def test_dask_local_starts_and_tears_down_its_own_cluster(plan):
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    r = poscon.montecarlo("paper-repaired", 8, seed=2, steps=40, faults=plan, executor="dask://local", workers=2)
    after = {p.pid for p in psutil.Process().children(recursive=True)}
    assert after <= before  # every process it started is gone
    assert r == poscon.montecarlo("paper-repaired", 8, seed=2, steps=40, faults=plan, workers=1)


# ---- errors: exit 2 naming the flag, nothing written --------------------------------------------

def _refused(tmp_path: Path, capsys, executor: str, *extra: str) -> str:
    out = tmp_path / "never"
    assert cli(["montecarlo", "paper", "--runs", "3", "--steps", "10", *extra, "--executor", executor,
                "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert not out.exists()
    return err.strip()


@pytest.mark.parametrize("executor,problem", [
    ("dask", "expected 'local', 'dask://HOST:PORT' or 'dask://local', found 'dask'"),
    ("tcp://127.0.0.1:8786", "expected 'local', 'dask://HOST:PORT' or 'dask://local', found 'tcp://127.0.0.1:8786'"),
    ("dask://host", "found 'dask://host' (a scheduler needs HOST and PORT)"),
    ("dask://:8786", "found 'dask://:8786' (a scheduler needs HOST and PORT)"),
    ("dask://host:port", "'dask://host:port': the port must be a number in 1..65535"),
    ("dask://host:70000", "'dask://host:70000': the port must be a number in 1..65535"),
    ("dask://host:8786/path", "found 'dask://host:8786/path'"),
])
def test_bad_urls(tmp_path, capsys, executor, problem):
    err = _refused(tmp_path, capsys, executor)
    assert err.startswith("poscon montecarlo: error: --executor: ") and err.endswith(problem)
    with pytest.raises(poscon.ScenarioError) as e:
        poscon.montecarlo("paper", 3, executor=executor)
    assert e.value.where == "executor"


def test_workers_are_not_for_a_scheduler(tmp_path, capsys):
    err = _refused(tmp_path, capsys, "dask://127.0.0.1:8786", "--workers", "2")
    assert err.startswith("poscon montecarlo: error: --workers: not with the scheduler dask://127.0.0.1:8786")


def test_no_scheduler_there(tmp_path, capsys):
    with socket.socket() as s:  # a port nobody listens on: bound, then released
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    err = _refused(tmp_path, capsys, f"dask://127.0.0.1:{port}")
    assert err.startswith(f"poscon montecarlo: error: --executor: no Dask scheduler answered at "
                          f"dask://127.0.0.1:{port} within {_executor.CONNECT_TIMEOUT:g} s")


def test_something_else_there(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()

        def answer() -> None:  # an HTTP server's reply, to whatever comes
            conn, _ = s.accept()
            with conn:
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n" * 8)

        t = threading.Thread(target=answer, daemon=True)
        t.start()
        err = _refused(tmp_path, capsys, f"dask://127.0.0.1:{s.getsockname()[1]}")
        t.join(5)
    assert "is not a Dask scheduler (its answer does not decode" in err


def test_a_worker_is_not_the_scheduler(cluster, tmp_path, capsys):
    worker = next(iter(cluster.scheduler_info["workers"]))
    assert _refused(tmp_path, capsys, _url(worker)).endswith("is not a Dask scheduler (it is a Dask Worker)")


def test_dask_not_installed(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # what `import distributed` finds without Dask
    err = _refused(tmp_path, capsys, "dask://127.0.0.1:8786")
    assert err == ("poscon montecarlo: error: --executor: a Dask executor needs Dask distributed: "
                   "pip install 'poscon[cluster]'")


def test_a_scheduler_without_workers(tmp_path, capsys):
    with _cluster(0) as c:
        err = _refused(tmp_path, capsys, _url(c.scheduler_address))
    assert err.endswith(f"has no worker (none joined within {_executor.CONNECT_TIMEOUT:g} s)")


NO_POSCON = '''
import sys


class NoPoscon:
    """A worker where poscon is not installed."""

    def find_spec(self, name, path=None, target=None):
        if name == "poscon" or name.startswith("poscon."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, NoPoscon())
'''


@pytest.mark.parametrize("preload,problem", [
    (NO_POSCON, "cannot import poscon (ModuleNotFoundError: No module named 'poscon'): install poscon"),
    ("import numpy\nnumpy.__version__ = '0.0'\n", "with numpy 0.0, this process poscon"),
])
def test_workers_that_cannot_run_the_study(tmp_path, capsys, preload, problem):
    script = tmp_path / "preload.py"
    script.write_text(preload, encoding="utf-8")
    with _cluster(1, preload=[str(script)], silence_logs=50) as c:  # 50: the worker's failed probe stays quiet
        err = _refused(tmp_path, capsys, _url(c.scheduler_address))
    assert err.startswith("poscon montecarlo: error: --executor: the Dask worker tcp://127.0.0.1:") and problem in err


def test_help_and_a_local_study_import_no_dask():
    code = ("import contextlib, io, json, sys\nfrom poscon.coordinator.cli import main\nimport poscon\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        main(['montecarlo', '--help'])\n    except SystemExit:\n        pass\n"
            "poscon.montecarlo('paper', 2, steps=5, workers=1)\n"
            "print(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    loaded = {m.split(".")[0] for m in json.loads(out.stdout.splitlines()[-1])}
    assert not loaded & {"dask", "distributed", "tornado"}
