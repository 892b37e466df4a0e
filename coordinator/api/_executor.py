"""Where the runs of a study go (``poscon montecarlo --executor``, ``poscon.montecarlo(executor=)``):

    local               this machine: a process pool of ``workers`` processes (default: every
                        core; 1: in this process)
    dask://HOST:PORT    the workers of the Dask scheduler at HOST:PORT (``pip install 'poscon[cluster]'``)
    dask://local        a Dask cluster of ``workers`` processes (default: every core) on this
                        machine, started for the study and torn down after it

A study is a list of jobs, each a chunk of runs (``chunk_size``: a few jobs per worker slot, at
most CHUNK_MAX runs each, so that tiny runs do not each pay a task's round trip), all submitted at
once. Each job's result goes back into its place, so the result depends neither on the executor
nor on the number of workers nor on the order in which jobs complete; progress is reported as
they complete.

A Dask cluster is probed before it gets a job: the scheduler must answer within CONNECT_TIMEOUT
and have a worker, and every worker must import the job's module and run the same poscon and
numpy as this process (runs are bit-for-bit the local ones only then). Every problem found is a
``ScenarioError`` of ``executor`` (the ``--executor`` flag). Dask is imported only here, and only
when a Dask executor is used.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Callable, Sequence

from poscon.shared.errors import RunError, ScenarioError

CHUNK_MAX = 64
"""Runs per job at most: small enough to spread over the workers and report progress."""

JOBS_PER_SLOT = 4
"""Jobs per worker slot (a process, or a Dask worker thread) when runs are plenty: a slow worker
or a late job then delays the study by a quarter of a slot's share, not all of it."""

CONNECT_TIMEOUT = 3.0
"""Seconds a Dask scheduler has to answer, and to have at least one worker."""

INSTALL = "pip install 'poscon[cluster]'"

_GRAMMAR = "expected 'local', 'dask://HOST:PORT' or 'dask://local'"

_PROBE = "__import__('poscon._executor', fromlist=['versions']).versions(module)"
"""What a Dask worker is asked, through the builtin ``eval``: a function of poscon's own could not
even be unpickled on a worker without poscon, which is the first thing asked."""


@dataclasses.dataclass(frozen=True)
class ExecutorSpec:
    """An executor as written, checked (``parse``)."""

    kind: str
    """"local" or "dask"."""
    address: str | None
    """The Dask scheduler's ``tcp://HOST:PORT``; None for the local pool and for dask://local."""
    workers: int | None
    """Processes of the local pool or of dask://local (None: every core)."""
    text: str
    """As written, for messages."""


def parse(text: str | None, workers: int | None = None) -> ExecutorSpec:
    """The executor ``text`` names (None: local) with ``workers`` processes; ScenarioError of
    ``executor`` for anything else, of ``workers`` beside a scheduler (whose workers are its own)."""
    if text is None or text == "local":
        return ExecutorSpec("local", None, workers, "local")
    if not isinstance(text, str):
        raise ScenarioError("executor", f"{_GRAMMAR}, found {type(text).__name__}")
    from urllib.parse import urlsplit

    url = urlsplit(text.strip())
    if url.scheme != "dask" or url.path or url.query or url.fragment or url.username or url.password:
        raise ScenarioError("executor", f"{_GRAMMAR}, found {text!r}")
    if url.netloc == "local":
        return ExecutorSpec("dask", None, workers, text)
    try:
        host, port = url.hostname, url.port
    except ValueError:  # urlsplit's message for a port that is no number or out of range
        raise ScenarioError("executor", f"{text!r}: the port must be a number in 1..65535") from None
    if not host or port is None or port == 0:
        raise ScenarioError("executor", f"{_GRAMMAR}, found {text!r} (a scheduler needs HOST and PORT)")
    if workers is not None:
        raise ScenarioError("workers", f"not with the scheduler {text} (its workers are its own; "
                                       "--workers sizes local and dask://local)")
    return ExecutorSpec("dask", f"tcp://{f'[{host}]' if ':' in host else host}:{port}", None, text)


def chunk_size(total: int, slots: int) -> int:
    """Runs per job for ``total`` runs over ``slots`` worker slots (module docstring)."""
    return max(1, min(CHUNK_MAX, total // (JOBS_PER_SLOT * slots) or 1))


def run(spec: ExecutorSpec, fn: Callable[[Any], list[Any]], total: int, jobs_for: Callable[[int], Sequence[Any]],
        progress: Callable[[int, int], None] | None = None) -> list[list[Any]]:
    """``fn(job)`` of every job of ``jobs_for(runs per job)``, in job order. ``fn`` is a module-level
    function returning one item per run of its job; ``total`` runs in all; ``progress(done, total)``
    is called as jobs complete."""
    with _opened(spec, total, fn.__module__) as pool:
        jobs = list(jobs_for(chunk_size(total, pool.slots)))
        parts: list[list[Any] | None] = [None] * len(jobs)
        done = 0
        for i, part in pool.unordered(fn, jobs):
            parts[i] = part
            done += len(part)
            if progress:
                progress(done, total)
    return parts  # type: ignore[return-value]  # unordered() yields every job once, or raises


@contextmanager
def _opened(spec: ExecutorSpec, total: int, module: str) -> Iterator[Any]:
    if spec.kind == "local":
        yield _LocalPool(spec.workers or min(os.cpu_count() or 1, max(1, total // JOBS_PER_SLOT)))
    else:
        with _dask_client(spec, module) as client:
            yield _DaskPool(client, sum(client.nthreads().values()))


class _LocalPool:
    """Jobs in processes of this machine (spawned: nothing of the parent's state is inherited),
    or in this process for one worker."""

    def __init__(self, slots: int) -> None:
        self.slots = slots

    def unordered(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        if self.slots == 1:
            yield from enumerate(map(fn, jobs))
            return
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from multiprocessing import get_context

        ex = ProcessPoolExecutor(max_workers=self.slots, mp_context=get_context("spawn"))
        try:
            index = {ex.submit(fn, job): i for i, job in enumerate(jobs)}
            for f in as_completed(index):
                yield index[f], f.result()
        finally:
            ex.shutdown(wait=True, cancel_futures=True)  # an error or Ctrl-C: the queued jobs never start


class _DaskPool:
    """Jobs on the workers of a Dask client; what is left of an interrupted study is cancelled."""

    def __init__(self, client: Any, slots: int) -> None:
        self.client = client
        self.slots = slots

    def unordered(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        from distributed import KilledWorker, as_completed

        futures = self.client.map(fn, jobs, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for f, part in as_completed(futures, with_results=True, loop=self.client.loop):
                yield index[f.key], part
        except KilledWorker as e:
            raise RunError(f"Dask workers died running a job of the study, {len(jobs)} jobs in all ({e})") from None
        except ImportError as e:
            raise ScenarioError("executor", f"a Dask worker cannot import poscon or what it needs ({e})") from None
        finally:
            self.client.cancel(futures)


def _dask() -> Any:
    try:
        import distributed
    except ImportError:
        raise ScenarioError("executor", f"a Dask executor needs Dask distributed: {INSTALL}") from None
    return distributed


@contextmanager
def _dask_client(spec: ExecutorSpec, module: str) -> Iterator[Any]:
    """A client of the scheduler of ``spec`` (of a LocalCluster started here for dask://local),
    its workers probed; closed, and the cluster torn down, on the way out."""
    distributed = _dask()
    from contextlib import ExitStack

    with ExitStack() as stack:
        if spec.address is None:
            import logging

            # the scheduler serves HTTP even without a dashboard, on 8787 unless told: any free port
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=spec.workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                host="127.0.0.1", dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                silence_logs=logging.ERROR))
            address = cluster.scheduler_address
        else:
            address = spec.address
            _identify(spec.text, address)
        client = stack.enter_context(distributed.Client(address, timeout=CONNECT_TIMEOUT, set_as_default=False))
        try:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
        except TimeoutError:
            raise ScenarioError("executor", f"the scheduler at {spec.text} has no worker "
                                            f"(none joined within {CONNECT_TIMEOUT:g} s)") from None
        _check_workers(client, module)
        yield client


def _identify(text: str, address: str) -> None:
    """That a Dask scheduler answers at ``address`` within CONNECT_TIMEOUT. Asked before a Client is
    made: a Client that fails to connect is left behind half made, and stalls the interpreter's exit
    with a traceback."""
    import asyncio

    from distributed.comm import connect

    async def identity() -> Any:
        comm = await connect(address, timeout=CONNECT_TIMEOUT)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    from concurrent.futures import ThreadPoolExecutor

    try:
        with ThreadPoolExecutor(1) as thread:  # an event loop of its own: the caller's may run one (Jupyter)
            answer = thread.submit(asyncio.run, asyncio.wait_for(identity(), CONNECT_TIMEOUT)).result()
    except (OSError, asyncio.TimeoutError):  # refused, unreachable, unknown host, or silent
        raise ScenarioError("executor", f"no Dask scheduler answered at {text} within {CONNECT_TIMEOUT:g} s "
                                        "(started with `dask scheduler`, its workers with `dask worker "
                                        "tcp://HOST:PORT`?)") from None
    except Exception as e:  # whatever else answered there speaks no Dask: its bytes fail to decode somehow
        raise ScenarioError("executor", f"{text} is not a Dask scheduler (its answer does not decode: "
                                        f"{type(e).__name__})") from None
    kind = answer.get("type") if isinstance(answer, dict) else None
    if kind != "Scheduler":
        raise ScenarioError("executor", f"{text} is not a Dask scheduler (" + (
            f"it is a Dask {kind})" if isinstance(kind, str) else f"it answered {str(answer)[:60]!r})"))


def versions(module: str) -> tuple[str | None, str]:
    """(poscon's version, or None without package metadata; numpy's) in this process, once
    ``module`` is imported: what a worker is asked (``_PROBE``) and this process compares."""
    import importlib
    import importlib.metadata

    import numpy

    importlib.import_module(module)
    try:
        mine: str | None = importlib.metadata.version("poscon")
    except importlib.metadata.PackageNotFoundError:
        mine = None
    return mine, numpy.__version__


def _check_workers(client: Any, module: str) -> None:
    """Every worker imports ``module`` and runs this process's poscon and numpy (module docstring)."""
    here = versions(module)
    for worker, answer in sorted(client.run(eval, _PROBE, {"module": module}, on_error="return").items()):
        if isinstance(answer, BaseException):
            raise ScenarioError("executor", f"the Dask worker {worker} cannot import poscon "
                                            f"({type(answer).__name__}: {answer}): install poscon {here[0] or ''}"
                                            .rstrip() + " where the workers run")
        if tuple(answer) != here:
            raise ScenarioError("executor", f"the Dask worker {worker} runs poscon {answer[0]} with numpy "
                                            f"{answer[1]}, this process poscon {here[0]} with numpy {here[1]}: "
                                            "runs are identical only with the same versions")
