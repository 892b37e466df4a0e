"""The record of a distributed run, filled as the agents' blocks arrive: ``Recorder``.

The clock (``clock.Clock``) decides which steps of which agent belong to the run and hands them
here: each follower's rows as they came (the ``record.rows`` layout, never taken apart), the
leader's x0, sigma(k) of every step it granted, and the faults it finds as the run goes (links
lost, followers absent: ``add_faults``). The recorder

- hands every newly completed range of steps to the sink (``RerunSink.log_block``: the rows as
  stored, no copy and no per-step dicts), when the clock says they are complete;
- with a run directory given at construction (``out``), streams the complete steps to it as the
  run goes (``record.rundir.start_run_dir``: design, scenario and a ``"status": "running"``
  summary first, then ``trajectory.stream``), at least every ``FLUSH_STEPS`` complete steps or
  ``FLUSH_PERIOD`` seconds, and lets go of every chunk that is on disk and fed to the sink: its
  memory does not grow with T, and a killed clock leaves a readable record up to its last flush;
- keeps the run's fault record: the plan's realization (``fault_drops``, ``fault_delays``,
  ``fault_absent``: the effective graph of every step) merged with what ``add_faults`` adds
  (``viz.faults.FaultRecord``), written with the steps it concerns and handed to the sink per
  block (as ``poscon replay`` does), so the view shows each link leave and rejoin the graph;
- writes the run directory at the end (``write``: ``trajectory.npz`` and ``summary.json`` from the
  stream, a frame at a time, every file atomic), with the runtime part of ``summary.json``
  (status, drops, timings, the clock's peak memory) composed from the clock's ``Outcome``, and
  under faults the ``"faults"`` object ``poscon simulate`` writes (``theory.fault_checks``).

Without ``out`` (tests, in-process runs) everything stays in memory until ``write``.
Storage is in chunks of ``CHUNK`` steps, allocated as steps arrive, so memory follows the steps
in flight and not the T planned.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

from poscon.coordinator.viz.faults import BlockFaults, FaultRecord
from poscon.shared import atomic
from poscon.shared.errors import RunError
from poscon.shared.model.fault_realization import FaultRealization
from poscon.shared.model.gains import Design
from poscon.shared.model.scenario import Scenario
from poscon.shared.record.rows import NO_INPUT, Shapes
from poscon.shared.record.rundir import finish_run_dir, start_run_dir
from poscon.shared.record.stream import StreamWriter
from poscon.shared.record.trajectory import Trajectory, trajectory_from_arrays, trajectory_from_rows
from poscon.shared.transport.options import RuntimeOptions

CHUNK = 1024
"""Steps per storage chunk: small against a long run, large against a grant window (<= 256)."""
FLUSH_STEPS = 256
"""Complete steps not yet on disk that make a flush due (``completed``)."""
FLUSH_PERIOD = 1.0
"""Seconds after which complete steps not yet on disk are flushed, however few (slow runs)."""
NO_GRAPH = -1
"""sigma of the final step T, which has no graph (what the sink expects there)."""


class BlockSink(Protocol):
    """What the recorder feeds (``RerunSink`` is one): ranges of complete steps, in step order,
    contiguous across calls; arrays may be views, the sink copies what it keeps."""

    def log_block(self, first: int, sigma: Sequence[int] | np.ndarray, x0: np.ndarray,
                  rows: Mapping[int, np.ndarray], faults: BlockFaults | None = None) -> None: ...


class _Chunks:
    """Rows of one signal (a follower's record rows, x0, sigma) by step, in chunks of CHUNK steps."""

    def __init__(self, tail: tuple[int, ...], dtype: type) -> None:
        self.tail, self.dtype = tail, dtype
        self.chunks: dict[int, np.ndarray] = {}

    def put(self, first: int, rows: np.ndarray) -> None:
        """Store rows (S, *tail) as steps first .. first+S-1."""
        done, S = 0, len(rows)
        while done < S:
            c, off = divmod(first + done, CHUNK)
            chunk = self.chunks.get(c)
            if chunk is None:
                chunk = self.chunks[c] = np.empty((CHUNK, *self.tail), dtype=self.dtype)
            n = min(S - done, CHUNK - off)
            chunk[off:off + n] = rows[done:done + n]
            done += n

    def view(self, first: int, stop: int) -> np.ndarray:
        """Steps first .. stop-1, all in one chunk: a view."""
        c, off = divmod(first, CHUNK)
        assert stop - c * CHUNK <= CHUNK, "a view stays inside one chunk"
        return self.chunks[c][off:off + stop - first]

    def drop(self, done: int) -> None:
        """Let go of every chunk whose steps are all <= done."""
        for c in [c for c in self.chunks if (c + 1) * CHUNK - 1 <= done]:
            del self.chunks[c]

    def gather(self, stop: int) -> np.ndarray:
        """Steps 0 .. stop-1 in one array (a copy)."""
        n = -(-stop // CHUNK)
        if n == 0:
            return np.empty((0, *self.tail), dtype=self.dtype)
        return np.concatenate([self.chunks[c] for c in range(n)])[:stop]


@dataclass(frozen=True, kw_only=True)
class Outcome:
    """What the clock knows at the end of a run, for its record."""

    error: RunError | None
    """Why the run was aborted, or None if it completed."""
    last_complete: int
    """Last step every agent delivered (-1: none)."""
    agents: int
    window: int
    rate: float | None
    deadline: float
    grants: int
    """Grants sent (heartbeats included)."""
    dropped: dict[str, dict[str, int] | None]
    """Drop counts per reason: "clock" and each agent by name; None for an agent that sent no report."""
    roll_call_s: float | None
    """Seconds from the clock's start to step 0's grant (None: the roll call never completed)."""
    step0_wall_time: float | None
    """Wall time of step 0's grant."""
    run_s: float | None
    """Seconds from step 0's grant to the completion of step T (None: not completed)."""


def runtime_summary(outcome: Outcome, opts: RuntimeOptions, run_id: str, T: int) -> dict[str, Any]:
    """The ``summary.json`` entries of a distributed run beyond those of ``poscon simulate``."""
    totals: dict[str, int] = {}
    for d in outcome.dropped.values():
        for k, v in (d or {}).items():
            totals[k] = totals.get(k, 0) + v
    run_s = outcome.run_s
    extra: dict[str, Any] = {
        "status": "ok" if outcome.error is None else "aborted",
        "dropped": {"total": totals, "by_agent": outcome.dropped},
        "runtime": {
            "run_id": run_id, "agents": outcome.agents, "window": outcome.window,
            "rate": outcome.rate, "deadline": outcome.deadline, "mode": opts.mode or "peer",
            "transport": opts.listen[0].split("/")[0] if opts.listen else None, "sched": opts.sched,
            "last_complete_step": outcome.last_complete, "grants": outcome.grants,
            "roll_call_s": outcome.roll_call_s,
            "step0_wall_time": outcome.step0_wall_time,
            "run_s": run_s,
            "steps_per_s": (T / run_s) if run_s else None,
        },
    }
    if outcome.error is not None:
        e = outcome.error
        extra["error"] = {"message": str(e), "agent": e.agent, "step": e.step}
    return extra


class Recorder:
    """A run's record as it arrives, its feed to the sink, its stream and its run directory.

    ``granted``, ``add_leader``, ``add_rows`` and ``add_faults`` run in the clock's callbacks
    (under its lock); ``completed`` runs on the clock's main thread and only reads steps that are
    complete, which nobody writes again.
    """

    def __init__(self, sc: Scenario, T: int, sink: BlockSink | None = None,
                 faults: FaultRealization | None = None, *, out: Path | str | None = None,
                 design: Design | None = None, seed: int | None = None) -> None:
        """``out``: the run directory to stream to (then ``design`` is needed, ``seed`` is the
        run's); it is started here, before any step."""
        self.sc, self.T, self.sink = sc, T, sink
        self.fault_record = None if faults is None else FaultRecord(faults.arrays())
        """The run's fault record (planned and found), cut per block for the sink and the stream;
        None: no plan and no fault found yet (the record then has no fault arrays)."""
        self.shapes = Shapes.of(sc)
        self.sigma = _Chunks((), np.int64)
        self.x0 = _Chunks((self.shapes.n0,), np.float64)
        self.rows = {fid: _Chunks((self.shapes.row_width(fid),), np.float64) for fid in self.shapes.followers}
        self.u = {fid: self.shapes.row_slices(fid).u for fid in self.shapes.followers}
        self.sigma.put(T, np.array([NO_GRAPH]))
        self.fed = -1
        """Last step handed to the sink."""
        self.sink_error: str | None = None
        """Set if the sink broke its promise never to raise (then it is fed no more)."""
        self.out = None if out is None else Path(out)
        self.writer: StreamWriter | None = None
        self.written = -1
        """Last step in the stream."""
        self.flushed_at = time.monotonic()
        self.stream_error: str | None = None
        """Set if writing the stream failed (then nothing more is written or let go of)."""
        if self.out is not None:
            if design is None:
                raise ValueError("a Recorder that streams to a run directory needs the design")
            self.writer = start_run_dir(self.out, sc, design, T, seed)

    # -- filled by the clock's callbacks -------------------------------------------------------

    def granted(self, first: int, graphs: Sequence[int]) -> None:
        """sigma(first + j) = graphs[j]: the graphs of newly granted steps, as the clock decided."""
        self.sigma.put(first, np.asarray(graphs, dtype=np.int64))

    def add_leader(self, first: int, x0: np.ndarray) -> None:
        """x0 (S, n0) of steps first .. first+S-1."""
        self.x0.put(first, x0)

    def add_rows(self, fid: int, first: int, rows: np.ndarray) -> None:
        """Follower ``fid``'s record rows (S, width) of steps first .. first+S-1. The u a
        follower files for the final step T is not an input of the run: stored as ``NO_INPUT``."""
        self.rows[fid].put(first, rows)
        if first <= self.T < first + len(rows):
            self.rows[fid].view(self.T, self.T + 1)[0, self.u[fid]] = NO_INPUT

    def add_faults(self, drops: np.ndarray | None = None, absent: np.ndarray | None = None) -> None:
        """Faults found during the run, in the record form of ``model.fault_realization``: drop
        rows (D, 3) [k, j, i] (link j -> i in use at step k and not used), absence rows (A, 3)
        [i, start, stop] (``stop`` may exceed T for an absence still open: cut when written).
        Merged into the record (sorted, unique, touching absences of one follower one); from the
        first call on the record has fault arrays, plan or not. Call it before the steps it
        concerns are reported complete (``completed``): rows of steps already written are not."""
        if self.fault_record is None:
            self.fault_record = FaultRecord()
        self.fault_record.add(drops, absent)

    # -- the clock's main thread ---------------------------------------------------------------

    def wants(self, upto: int) -> bool:
        """Whether ``completed(upto)`` has work now: a sink to feed, or a flush due."""
        return self.sink is not None or (self.writer is not None and upto - self.written >= FLUSH_STEPS)

    def completed(self, upto: int) -> None:
        """Steps 0 .. upto are complete: hand the new ones to the sink, one block per chunk;
        stream them when a flush is due; let go of what is on disk and fed."""
        while self.fed < upto:
            first = self.fed + 1
            stop = min(upto + 1, (first // CHUNK + 1) * CHUNK)
            if self.sink is not None:
                try:
                    # the fault rows only under faults: a run without any calls as it always did
                    extra = {} if self.fault_record is None else {"faults": self.fault_record.block(first, stop)}
                    self.sink.log_block(first, self.sigma.view(first, stop), self.x0.view(first, stop),
                                        {fid: c.view(first, stop) for fid, c in self.rows.items()}, **extra)
                except Exception as e:  # noqa: BLE001 -- the run goes on; the error is reported at the end
                    self.sink_error = f"the Rerun sink failed at step {first}: {type(e).__name__}: {e}"
                    self.sink = None
            self.fed = stop - 1
        if self.writer is not None and upto > self.written and (
                upto - self.written >= FLUSH_STEPS or time.monotonic() - self.flushed_at >= FLUSH_PERIOD):
            self._flush(upto)

    def _flush(self, upto: int) -> None:
        """Stream steps written+1 .. upto (complete), a frame per chunk; then let go of the chunks
        on disk and fed, and of the fault rows before them."""
        w = self.writer
        if w is None or self.stream_error is not None:
            return
        while self.written < upto:
            first = self.written + 1
            stop = min(upto + 1, (first // CHUNK + 1) * CHUNK)
            fr = self.fault_record
            try:
                w.append(first, self.sigma.view(first, stop), self.x0.view(first, stop),
                         {fid: c.view(first, stop) for fid, c in self.rows.items()},
                         None if fr is None else fr.pieces(first, min(stop, self.T)))
            except OSError as e:
                self.stream_error = f"the run record could not be written to {w.path}: {e}"
                return
            self.written = stop - 1
        self.flushed_at = time.monotonic()
        done = min(self.fed, self.written)
        for store in (self.sigma, self.x0, *self.rows.values()):
            store.drop(done)
        if self.fault_record is not None:
            self.fault_record.forget(done + 1)

    def trajectory(self, K: int) -> Trajectory:
        """The Trajectory of steps 0 .. K (K >= 0, all complete), with the fault record of steps < K."""
        if self.writer is not None:
            self._flush(K)
            self._check_stream()
            with self.writer.record(K) as rec:
                return trajectory_from_arrays({name: rec[name] for name in rec}, str(rec.path))
        fr = self.fault_record
        return trajectory_from_rows(self.shapes, self.sc.leader.C, self.sigma.gather(K), self.x0.gather(K + 1),
                                    {fid: c.gather(K + 1) for fid, c in self.rows.items()},
                                    tuple(g.name for g in self.sc.graphs), faults=None if fr is None else fr.record())

    def _check_stream(self) -> None:
        if self.stream_error is not None:
            raise RunError(self.stream_error, agent="clock", step=self.written + 1)

    def write(self, out: Path, design: Design, extra: dict[str, Any], *, last_complete: int,
              seed: int | None) -> None:
        """The run directory of steps 0 .. last_complete, ``extra`` added to ``summary.json``;
        with no step complete, ``summary.json`` alone (``"complete": false``) beside what was
        started. A recorder that streams writes its own directory (``out`` as constructed)."""
        if self.writer is None:
            if last_complete < 0:
                self._summary_alone(Path(out), extra)
                return
            self.out, self.writer = Path(out), start_run_dir(out, self.sc, design, self.T, seed)
        out = self.out
        self._flush(last_complete)
        self._check_stream()
        if last_complete < 0:
            self.writer.close()
            self.writer.path.unlink(missing_ok=True)
            self._summary_alone(out, extra)
            return
        with self.writer.record(last_complete) as rec:
            if rec.has_faults:
                from poscon.shared.theory.fault_checks import fault_summary  # scipy: the clock's side only

                extra = {**extra, "faults": fault_summary(rec.ends(), self.sc, design.mu, design.P0)}
        summary = finish_run_dir(out, self.sc, design, self.writer, extra, seed)
        if isinstance(summary.get("runtime"), dict):  # measured last: the end of the run included
            summary["runtime"] = {**summary["runtime"], "max_rss_mb": max_rss_mb()}
            atomic.write_json(out / "summary.json", summary)

    def _summary_alone(self, out: Path, extra: dict[str, Any]) -> None:
        out.mkdir(parents=True, exist_ok=True)
        atomic.write_text(out / "summary.json", json.dumps({"scenario": self.sc.name, "steps": 0,
                                                            "planned_steps": self.T, "complete": False, **extra},
                                                           indent=2) + "\n")


def max_rss_mb() -> float:
    """This process's peak resident memory so far (ru_maxrss), MB."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
