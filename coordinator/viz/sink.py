"""Live Rerun view of a run, and its ``run.rrd``: ``RerunSink``, the one object a run talks to.

The recorder (or ``poscon replay``) calls ``log_block`` with every batch of newly completed steps,
in the ``record.rows`` layout, and under a fault plan the fault record of those steps
(``faults.BlockFaults``). That call only copies the rows into a preallocated ``Block``. A
ticker thread hands the block off every ``flush_interval`` (0.2 s for the paper example), or at
once when it is full, to one ``Channel`` per output (the file, a viewer, a spawned viewer, a web
server), which encodes and sends it in its own thread (``channel.py``, ``encoding.py``).

So a slow, absent or vanishing viewer costs the run nothing but that viewer's stream:

- nothing here ever raises into the caller; every failure is logged once (logger ``poscon.rerun``)
  and the output carries on or goes quiet (``stats`` says which);
- nothing here blocks the caller: an output's queue is bounded (``max_pending`` blocks) and a block
  that does not fit is dropped and counted;
- ``close`` waits at most ``LIVE_CLOSE_TIMEOUT`` for a live output (a file is always finished,
  footer included, within ``close_timeout``);
- ``failures`` names every output whose product (``run.rrd``) is missing or incomplete: the caller
  turns them into an error the user sees. A live view that fails is a warning only.

Entity paths and the default layout are in ``blueprint.py``; the user's guide is README.md,
"Watching a run in Rerun".
Importing this module imports numpy only; rerun is imported by the channels' threads.
"""

from __future__ import annotations

import threading
import time
import uuid
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np

from poscon.coordinator.viz.blueprint import build_blueprint
from poscon.coordinator.viz.channel import Channel, WarnOnce
from poscon.coordinator.viz.encoding import LINK_STATES, Block, RunView
from poscon.coordinator.viz.faults import FAULT_LEVELS, BlockFaults, checked
from poscon.coordinator.viz.options import RerunOptions, auto_flush_interval

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

LIVE_CLOSE_TIMEOUT = 6.0
"""Seconds ``close`` waits for a live output (rerun's own connect attempt gives up after 5 s)."""


class RerunSink:
    """Streams a run into Rerun. Every public method returns quickly and never raises."""

    def __init__(self, opts: RerunOptions, scenario: "Scenario", design: "Design | None",
                 metadata: Mapping[str, Any] | None = None) -> None:
        self.opts = opts
        self._warn = WarnOnce()
        self._off = True
        self._closed = False
        self._start_error: str | None = None
        self._channels: list[Channel] = []
        self._lock = threading.Lock()
        self._steps = 0
        self._bad_steps = 0
        self._bad_faults = 0
        if not opts.enabled:
            return
        try:
            meta = dict(metadata or {})
            view = RunView.of(scenario, design, meta)
            self._shapes = view.shapes
            self._fids = tuple(view.shapes.followers)
            self._cap = opts.block_steps
            self._block = Block(self._cap, self._shapes)
            self._interval = (float(opts.flush_interval) if opts.flush_interval is not None
                              else auto_flush_interval(scenario.N))
            run_id = str(meta.get("run_id", meta.get("run id", "")) or "")
            recording_id = opts.recording_id or uuid.uuid4().hex
            for mode in opts.modes:
                self._channels.append(Channel(
                    mode, opts, view, recording_id=recording_id, recording_name=f"{scenario.name} {run_id}".strip(),
                    blueprint=lambda: build_blueprint(scenario, view.paths), warn=self._warn))
            for ch in self._channels:
                ch.start()
            self._tick_stop = threading.Event()
            self._ticker = threading.Thread(target=self._tick, name="poscon-rerun-tick", daemon=True)
            self._ticker.start()
            self._off = False
        except Exception as e:  # never into the caller
            self._start_error = f"{type(e).__name__}: {e}"
            self._warn("init", f"Rerun streaming disabled: {self._start_error}")

    # -- the hot path --------------------------------------------------------------------------

    def log_block(self, first: int, sigma: Sequence[int] | np.ndarray, x0: np.ndarray,
                  rows: Mapping[int, np.ndarray], faults: BlockFaults | None = None) -> None:
        """Buffer steps first .. first+S-1 (microseconds): sigma (S,) their graph indices (``NO_GRAPH``
        for step T), x0 (S, n0), rows {follower id: (S, Shapes.row_width(id))} in the ``record.rows``
        layout, and under faults the fault record of these steps (``FaultRecord.block``: links not
        used, delays, absences; None: none). The arrays are copied before this returns; a full block
        is handed off at once."""
        if self._off:
            return
        S = 0
        try:
            S = len(sigma)
            self._check(S, x0, rows)
            fv = None if faults is None else self._faults_of(faults, first, S)
            with self._lock:  # uncontended except when the ticker hands the block off
                done = 0
                while done < S:
                    b = self._block
                    if b.n and b.first + b.n != first + done:  # not contiguous: a block of its own
                        self._submit_locked()
                        b = self._block
                    if b.n == 0:
                        b.first = first + done
                    take = min(S - done, self._cap - b.n)
                    r, end = b.n, done + take
                    b.sigma[r:r + take] = sigma[done:end]
                    b.x0[r:r + take] = x0[done:end]
                    for fid in self._fids:
                        b.rows[fid][r:r + take] = rows[fid][done:end]
                    if fv is not None:
                        b.faults.append(fv)
                    b.n = r + take
                    done = end
                    if b.n == self._cap:
                        self._submit_locked()
            self._steps += S
        except Exception as e:
            self._bad_steps += max(S, 1)
            self._warn("log_block", f"steps {first}.. not streamed ({type(e).__name__}: {e}); "
                                    "later bad steps are counted in stats()")

    def _faults_of(self, faults: BlockFaults, first: int, S: int) -> BlockFaults | None:
        """Copies of the fault rows of steps first .. first+S-1; a malformed record costs only the
        faults' view of these steps (one warning), never the steps themselves."""
        try:
            return checked(faults)
        except Exception as e:
            self._bad_faults += S
            self._warn("faults", f"fault record of steps {first}.. not drawn ({type(e).__name__}: {e}); "
                                 "later ones are counted in stats()")
            return None

    def _check(self, S: int, x0: np.ndarray, rows: Mapping[int, np.ndarray]) -> None:
        """Exact shapes: numpy would broadcast a single row over S steps without a word."""
        sh = self._shapes
        if x0.shape != (S, sh.n0):
            raise ValueError(f"x0 has shape {x0.shape}, expected {(S, sh.n0)}")
        if len(rows) != len(self._fids):
            raise ValueError(f"rows of followers {sorted(rows)}, expected {sorted(self._fids)}")
        for fid in self._fids:
            shape = rows[fid].shape
            if shape != (S, sh.row_width(fid)):
                raise ValueError(f"rows of follower {fid} have shape {shape}, expected {(S, sh.row_width(fid))}")

    def mark_link(self, k: int, src: int, dst: int, state: str) -> None:
        """From step k on, the arc src -> dst (0 = leader) is ``state``: "ok" or "dropped".

        At every step where it is an arc of the current graph, a dropped arc leaves the graph's
        edges and gets a red ✕ beside it (a node of ``graph``), with an event line where it drops and where
        it is back, until it is marked "ok" again. For a change the block's fault record does not
        carry (``log_block(faults=...)`` draws the record's own drops, and the same way).
        """
        self._enqueue("mark_link", "state", state, LINK_STATES, lambda b: b.links.append(
            (int(k), int(src), int(dst), state)))

    def fault_event(self, k: int, kind: str, text: str) -> None:
        """A line "step k: text" in the events log, at the level of ``kind`` (``FAULT_LEVELS``:
        drop, restore, delay, crash, rejoin, freeze, late), for what the fault record does not
        hold (a follower frozen for s seconds, a neighbour state that came too late and was
        discarded, how a crash was detected). The record's own changes are drawn and logged without it."""
        self._enqueue("fault_event", "kind", kind, tuple(FAULT_LEVELS), lambda b: b.notes.append(
            (int(k), kind, str(text))))

    def _enqueue(self, call: str, field: str, value: str, allowed: Sequence[str],
                 add: Callable[[Block], None]) -> None:
        """Add a mark or a note to the current block (``add``), if ``value`` is one of ``allowed``."""
        if self._off:
            return
        try:
            if value not in allowed:
                self._warn(f"{call}-{field}-{value}", f"{call}: unknown {field} {value!r} "
                                                      f"({field}s: {', '.join(allowed)}); ignored")
                return
            with self._lock:
                add(self._block)
        except Exception as e:
            self._warn(call, f"{call} failed: {type(e).__name__}: {e}")

    def _submit_locked(self) -> None:
        """Hand the current block to every output (in order: the lock is held)."""
        b = self._block
        if b.n or b.links or b.notes:
            self._block = Block(self._cap, self._shapes)
            for ch in self._channels:
                ch.offer(b)

    def _tick(self) -> None:
        """Every ``flush_interval``: hand off what has been buffered, so that live viewers follow
        a slow or stalled run as well as a fast one."""
        while not self._tick_stop.wait(self._interval):
            try:
                with self._lock:
                    self._submit_locked()
            except Exception as e:  # pragma: no cover - offer() does not raise
                self._warn("tick", f"hand-off failed: {type(e).__name__}: {e}")

    # -- end -----------------------------------------------------------------------------------

    def close(self) -> None:
        """Send what is buffered, let every output finish (files get their footer), within
        ``close_timeout`` in all. Idempotent; never raises."""
        if self._closed:
            return
        self._closed = True
        if self._off:
            return
        try:
            self._tick_stop.set()
            with self._lock:
                self._submit_locked()
            start = time.monotonic()
            deadline = start + self.opts.close_timeout
            live_deadline = start + min(self.opts.close_timeout, LIVE_CLOSE_TIMEOUT)
            for ch in self._channels:
                ch.stop()
            # files first: they must be complete; a live stream that cannot drain in time is lost anyway
            for ch in sorted(self._channels, key=lambda c: c.mode != "save"):
                until = deadline if ch.mode == "save" else live_deadline
                ch.join(max(0.0, until - time.monotonic()))
                if ch.is_alive():
                    self._warn(f"close-{ch.mode}", f"{ch.mode}: did not finish within {until - start:g} s; "
                                                   "its stream may be incomplete")
        except Exception as e:
            self._warn("close", f"close failed: {type(e).__name__}: {e}")
        finally:
            self._off = True

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def failures(self) -> list[str]:
        """After ``close``: every output whose product is missing or incomplete because it failed
        (a ``save`` that could not write or finish its file), as a line naming the output. An
        absent, slow or vanishing live viewer is a warning, never listed here."""
        out = []
        if self._start_error is not None and "save" in self.opts.modes:
            out.append(f"save ({self.opts.save_path}): Rerun streaming could not start ({self._start_error})")
        for ch in self._channels:
            why = ch.failure()
            if why is not None:
                out.append(why)
        if self._bad_steps and "save" in self.opts.modes:
            out.append(f"save ({self.opts.save_path}): {self._bad_steps} steps not recorded "
                       "(rejected by log_block, see the warning)")
        return out

    def stats(self) -> dict[str, Any]:
        """Counters for summary.json: steps buffered, steps rejected, steps whose fault record was
        malformed (not drawn), and per output what was sent, dropped (queue full) and whether it failed."""
        return {
            "steps": self._steps,
            "bad_steps": self._bad_steps,
            "bad_fault_steps": self._bad_faults,
            "channels": {ch.mode: ch.stats() for ch in self._channels},
        }

    def backlog(self) -> int:
        """Blocks handed off but not yet sent, in the output furthest behind. A producer that may
        wait (``poscon replay``) keeps this below ``opts.max_pending`` so that nothing is dropped."""
        return max((ch.backlog() for ch in self._channels), default=0)

    def ready(self, timeout: float) -> bool:
        """Wait (at most ``timeout`` s) until every output has opened or given up.

        Optional: ``log_block`` never needs it (steps logged before are queued). A caller with idle
        time before step 0 (a roll call) may call it so that the outputs' start-up (``import
        rerun``, connecting, the blueprint) does not compete with the first steps for the GIL.
        """
        if self._off:
            return True
        deadline = time.monotonic() + timeout
        return all(ch.opened.wait(max(0.0, deadline - time.monotonic())) for ch in self._channels)

    @property
    def web_url(self) -> str | None:
        """The web viewer's URL in serve-web mode, once the output has started it."""
        for ch in self._channels:
            if ch.mode == "serve-web":
                return ch.web_url
        return None
