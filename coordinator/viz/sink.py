"""Live Rerun view of a run, and its ``run.rrd``: the only module that talks to Rerun.

The clock (or ``poscon replay``) calls ``log_step`` once per step. That call only copies the step's
vectors into one row of a preallocated numpy block (~5 us for the paper example). A ticker thread
hands the block off every ``flush_interval`` (0.2 s for the paper example), or at once when it is
full, to one background thread per output (*channel*: the file, a viewer, a spawned viewer, a web
server). Each channel imports rerun, opens its own ``RecordingStream`` (the channels of one sink
share the recording id), computes the derived quantities of the whole block with numpy, and sends
every per-step series of the block as one Arrow record batch (``rr.send_record_batch``: one native
call for all entities, 3x cheaper than one ``rr.send_columns`` per entity; sparse series -- u at the
last step, negative-entry markers, graph rows, events -- go with ``send_columns``).

So a slow, absent or vanishing viewer costs the run nothing but that viewer's stream:

- nothing here ever raises into the caller; every failure is logged once (logger ``poscon.rerun``)
  and the channel carries on or goes quiet (``RerunSink.stats`` says which);
- nothing here blocks the caller: a channel's queue is bounded (``max_pending`` blocks) and a block
  that does not fit is dropped and counted;
- connecting to a viewer, spawning one, and even ``import rerun`` (0.3 s) happen in the channel
  threads; ``close`` waits at most ``LIVE_CLOSE_TIMEOUT`` for a live channel (a file channel is
  always finished, footer included);
- "connect" with no viewer listening opens no gRPC sink (rerun would keep a never-connected one
  trying for 5 s, and hold the process that long at exit); it checks every
  ``ATTACH_PROBE_INTERVAL`` and attaches when a viewer appears, from that step on.

Derived per step (follower i, leader x0):  y0 = C0 x0,  e_i = y_i - y0,  w~_i = x0 - w_i and
||w~_i||_2,  min_j x_ij, and every entry of x_i, w_i, eta_i below -POSITIVITY_TOL (the run
summary's tolerance, ``shared.record``) flagged as an event: a text-log line and a marker at that
step. The graph of step k (the arcs of ``scenario.graphs[sigma]`` plus the leader arcs 0 -> i) is
logged at step 0 and whenever sigma(k) or a link's state (``mark_link``) changes. Entity paths
and the default layout are in ``blueprint.py``; the user's guide is ``RERUN.md``.

Importing this module imports numpy only; rerun (and pyarrow) are imported by the channels.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import queue
import shutil
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence
from urllib.parse import quote

import numpy as np

from poscon.shared.errors import ScenarioError
from poscon.shared.record.trajectory import POSITIVITY_TOL

from poscon.coordinator.viz.blueprint import (DROPPED_COLOR, LEADER, LEADER_COLOR, NEGATIVE_COLOR, EntityPaths,
                        build_blueprint, follower_color, node_positions)

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

log = logging.getLogger("poscon.rerun")

MODES: tuple[str, ...] = ("save", "connect", "spawn", "serve-web", "off")
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
"""Where a Rerun viewer started with plain ``rerun`` listens."""
URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
LINK_STATES = ("ok", "dropped")
MAX_EVENT_LINES = 1000
"""Negative-entry text lines per channel; beyond this only the markers continue."""
TIMELINE = "step"
MAX_BLOCK_FAILURES = 3
"""A channel gives up after this many blocks in a row failed to send."""
ATTACH_PROBE_INTERVAL = 1.0
"""connect with no viewer listening: seconds between checks whether one has appeared."""
LIVE_CLOSE_TIMEOUT = 6.0
"""Seconds ``close`` waits for a live channel (rerun's own connect attempt gives up after 5 s)."""


# ----------------------------------------------------------------------------------------------
# Options


@dataclass(frozen=True, kw_only=True)
class RerunOptions:
    """Where a run's Rerun stream goes. Validated when built; raises ``ScenarioError`` (exit 2)."""

    modes: tuple[str, ...] = ("save",)
    """Any of "save", "connect", "spawn", "serve-web", without repeats; ("off",) disables Rerun."""
    save_path: Path | None = None
    """The .rrd written by "save" (``run_dir/run.rrd`` from ``options_from_args``)."""
    url: str = DEFAULT_URL
    """The viewer or server "connect" streams to: ``rerun+http://HOST:PORT/proxy``."""
    spawn_port: int = 9876
    """Port of the viewer "spawn" starts (or finds already running)."""
    grpc_port: int = 9876
    """Port of the gRPC server "serve-web" hosts (the web viewer reads from it)."""
    web_port: int = 9090
    """Port of the HTTP server "serve-web" hosts the web viewer on."""
    flush_interval: float | None = None
    """Seconds between hand-offs to the channels: live viewers update this often. None: 0.2 s
    (rerun's own batching default) for up to 5 followers, growing with N to 1 s at 25 or more,
    because a hand-off costs the channel a fixed ~0.3 ms of CPU per follower (measured) whatever
    the number of steps in it."""
    block_steps: int = 2048
    """Steps per block; a full block is handed off at once."""
    max_pending: int = 64
    """Blocks a channel may have queued before new ones are dropped (and counted): 64 hand-offs
    are >= 12 s of a run, more than rerun's 5 s connect attempt; memory <= 64 x 1.1 MB (paper)."""
    close_timeout: float = 30.0
    """Seconds ``close`` waits, in all, for the channels to drain and finish their files."""
    application_id: str = "poscon"
    recording_id: str | None = None
    """Shared by all channels of a sink; a fresh uuid when None."""

    def __post_init__(self) -> None:
        modes = tuple(self.modes)
        object.__setattr__(self, "modes", modes)
        if not modes:
            raise ScenarioError("--rerun", "no mode given")
        for m in modes:
            if m not in MODES:
                raise ScenarioError("--rerun", f"unknown mode {m!r} (modes: {', '.join(MODES)})")
        if len(set(modes)) != len(modes):
            raise ScenarioError("--rerun", f"a mode is given twice: {list(modes)}")
        if "off" in modes and len(modes) > 1:
            raise ScenarioError("--rerun", f"'off' cannot be combined with other modes: {list(modes)}")
        if "save" in modes:
            if self.save_path is None:
                raise ScenarioError("--rerun save", "needs a file to write (save_path)")
            object.__setattr__(self, "save_path", Path(self.save_path))
        check_url(self.url)
        for name in ("spawn_port", "grpc_port", "web_port"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 < v < 65536:
                raise ScenarioError(f"--rerun: {name}", f"must be a port number 1..65535, found {v!r}")
        if "serve-web" in modes and self.grpc_port == self.web_port:
            raise ScenarioError("--rerun serve-web", f"gRPC and web ports must differ (both {self.web_port})")
        if self.flush_interval is not None and not (
                isinstance(self.flush_interval, (int, float)) and 0 < self.flush_interval <= 10):
            raise ScenarioError("--rerun: flush_interval", f"must be in (0, 10] s, found {self.flush_interval!r}")
        for name in ("block_steps", "max_pending"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ScenarioError(f"--rerun: {name}", f"must be an integer >= 1, found {v!r}")
        if not self.close_timeout > 0:
            raise ScenarioError("--rerun: close_timeout", f"must be > 0, found {self.close_timeout!r}")

    @property
    def enabled(self) -> bool:
        return self.modes != ("off",)


def auto_flush_interval(n_followers: int) -> float:
    """0.2 s up to 5 followers, then 0.04 s per follower, at most 1 s."""
    return min(1.0, max(0.2, 0.04 * n_followers))


def check_url(url: str) -> str:
    """A rerun gRPC URL: ``rerun[+http|+https]://HOST:PORT/proxy``. Raises ``ScenarioError``."""
    if not isinstance(url, str) or not url.startswith(URL_SCHEMES) or not url.rstrip("/").endswith("/proxy"):
        raise ScenarioError("--rerun-url", f"expected rerun+http://HOST:PORT/proxy, found {url!r}")
    return url


class _RerunModeAction(argparse.Action):
    """``--rerun MODE`` or ``--rerun connect URL``, repeatable; collects (mode, url|None) pairs."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        vals = list(values)
        mode = vals[0]
        if mode not in MODES:
            parser.error(f"argument --rerun: invalid mode {mode!r} (choose from {', '.join(MODES)})")
        url = None
        if len(vals) > 2 or (len(vals) == 2 and mode != "connect"):
            parser.error(f"argument --rerun: only 'connect' takes a value (a URL), found {vals} "
                         "(put --rerun after the positional arguments)")
        if len(vals) == 2:
            url = vals[1]
            if not url.startswith(URL_SCHEMES):
                parser.error(f"argument --rerun connect: {url!r} is not a rerun URL "
                             "(rerun+http://HOST:PORT/proxy); put --rerun after the positional arguments")
        got = list(getattr(namespace, self.dest, None) or [])
        got.append((mode, url))
        setattr(namespace, self.dest, got)


def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--rerun MODE [URL]`` (repeatable, default save) and ``--rerun-url URL``."""
    g = parser.add_argument_group("Rerun visualization")
    g.add_argument(
        "--rerun", action=_RerunModeAction, nargs="+", metavar=("MODE", "URL"), dest="rerun", default=None,
        help="save (default: run.rrd in the run directory), connect [URL] (stream to a running "
             f"viewer, default {DEFAULT_URL}), spawn (start a viewer; needs a display), serve-web "
             "(host the web viewer, prints its URL), off. Repeatable: --rerun save --rerun connect.",
    )
    g.add_argument("--rerun-url", metavar="URL", default=None,
                   help="the viewer 'connect' streams to (implies --rerun connect)")
    g.add_argument("--rerun-web-port", metavar="PORT", type=int, default=9090,
                   help="HTTP port of the web viewer for serve-web (default 9090)")
    g.add_argument("--rerun-grpc-port", metavar="PORT", type=int, default=9876,
                   help="gRPC port of the spawned viewer / serve-web server (default 9876)")


def rerun_argv(args: argparse.Namespace) -> list[str]:
    """The ``add_rerun_args`` flags of ``args`` as command-line words again, for a launcher that
    passes them on to the clock process: ``["--rerun", "connect", URL, "--rerun", "save", ...]``."""
    out: list[str] = []
    for mode, url in getattr(args, "rerun", None) or []:
        out += ["--rerun", mode] + ([url] if url else [])
    if getattr(args, "rerun_url", None):
        out += ["--rerun-url", args.rerun_url]
    for flag, dest, default in (("--rerun-web-port", "rerun_web_port", 9090),
                                ("--rerun-grpc-port", "rerun_grpc_port", 9876)):
        v = getattr(args, dest, default)
        if v != default:
            out += [flag, str(v)]
    return out


def options_from_args(args: argparse.Namespace, run_dir: Path | str | None, *,
                      save_name: str = "run.rrd", default_modes: Sequence[str] = ("save",),
                      recording_id: str | None = None) -> RerunOptions:
    """The ``RerunOptions`` of parsed ``add_rerun_args`` flags; "save" writes ``run_dir/save_name``.

    With no ``--rerun`` flag the modes are ``default_modes`` ("save" for runs; replay uses "connect").
    Raises ``ScenarioError`` (exit code 2) for an invalid combination.
    """
    pairs: list[tuple[str, str | None]] = list(getattr(args, "rerun", None) or [])
    url_flag = getattr(args, "rerun_url", None)
    if not pairs:
        pairs = [(m, None) for m in default_modes]
    if url_flag is not None and not any(m == "connect" for m, _ in pairs):
        pairs.append(("connect", None))
    modes: list[str] = []
    url = url_flag
    for m, u in pairs:
        if u is not None:
            if url is not None and u != url:
                raise ScenarioError("--rerun connect", f"two different URLs: {url!r} and {u!r}")
            url = u
        if m not in modes:
            modes.append(m)
    if "off" in modes and len(modes) > 1:
        raise ScenarioError("--rerun", f"'off' cannot be combined with other modes: {modes}")
    save_path = None
    if "save" in modes:
        if run_dir is None:
            raise ScenarioError("--rerun save", "there is no run directory to save run.rrd in")
        save_path = Path(run_dir) / save_name
    grpc_port = int(getattr(args, "rerun_grpc_port", 9876))
    return RerunOptions(
        modes=tuple(modes), save_path=save_path, url=url or DEFAULT_URL,
        spawn_port=grpc_port, grpc_port=grpc_port, web_port=int(getattr(args, "rerun_web_port", 9090)),
        recording_id=recording_id,
    )


# ----------------------------------------------------------------------------------------------
# Row layout: where each vector of a step lives in a block row


@dataclass(frozen=True)
class _Slot:
    fid: int
    x: slice
    w: slice
    y: slice
    eta: slice | None
    u: slice


@dataclass(frozen=True)
class _Layout:
    width: int
    x0: slice
    slots: tuple[_Slot, ...]

    @staticmethod
    def of(sc: "Scenario") -> "_Layout":
        off = 0

        def take(n: int) -> slice:
            nonlocal off
            s = slice(off, off + n)
            off += n
            return s

        x0 = take(sc.leader.n)
        slots = []
        for f in sc.followers:
            slots.append(_Slot(fid=f.id, x=take(f.n), w=take(sc.leader.n), y=take(f.q),
                               eta=take(f.n) if sc.controller == "output" else None, u=take(f.m)))
        return _Layout(width=off, x0=x0, slots=tuple(slots))


class _Block:
    """Up to ``cap`` consecutive steps, row r = step k[r]; written by the caller, then read-only."""

    __slots__ = ("k", "sigma", "data", "n", "links")

    def __init__(self, cap: int, width: int) -> None:
        self.k = np.empty(cap, dtype=np.int64)
        self.sigma = np.empty(cap, dtype=np.int64)
        """Graph index of step k[r], -1 for the final step T (no graph is used)."""
        self.data = np.empty((cap, width), dtype=np.float64)
        self.n = 0
        self.links: list[tuple[int, int, int, str]] = []
        """(k, src, dst, state) from ``mark_link``, in call order."""


class _WarnOnce:
    def __init__(self) -> None:
        self._seen: set[str] = set()
        self._lock = threading.Lock()

    def __call__(self, key: str, msg: str) -> None:
        with self._lock:
            if key in self._seen:
                return
            self._seen.add(key)
        log.warning("poscon rerun: %s", msg)


_STOP = object()


# ----------------------------------------------------------------------------------------------
# The sink


class RerunSink:
    """Streams a run into Rerun. Every public method returns quickly and never raises.

    ``log_step(k, sigma, x0, followers)`` once per step k = 0..T, in order: ``sigma`` the index into
    ``scenario.graphs`` used at step k (None at the final step T), ``x0`` (n0,), and ``followers``
    ``{id: {"x": (n,), "w": (n0,), "y": (q,), "eta": (n,) | None, "u": (m,) | None}}``.
    The arrays are copied at once; the caller may reuse them.
    """

    def __init__(self, opts: RerunOptions, scenario: "Scenario", design: "Design | None",
                 metadata: Mapping[str, Any] | None = None) -> None:
        self._warn = _WarnOnce()
        self._off = True
        self._closed = False
        self._channels: list[_Channel] = []
        self._lock = threading.Lock()
        self._steps = 0
        self._bad_steps = 0
        try:
            self.opts = opts
            if not opts.enabled:
                return
            self._layout = _Layout.of(scenario)
            ctx = _Context.build(opts, scenario, design, dict(metadata or {}), self._layout, self._warn)
            self._nan_u = {sl.fid: np.full(sl.u.stop - sl.u.start, math.nan) for sl in self._layout.slots}
            self._nan_eta = {sl.fid: np.full(sl.x.stop - sl.x.start, math.nan) for sl in self._layout.slots}
            self._cap = opts.block_steps
            self._block = _Block(self._cap, self._layout.width)
            self._interval = (float(opts.flush_interval) if opts.flush_interval is not None
                              else auto_flush_interval(scenario.N))
            for mode in opts.modes:
                self._channels.append(_Channel(mode, ctx))
            for ch in self._channels:
                ch.start()
            self._tick_stop = threading.Event()
            self._ticker = threading.Thread(target=self._tick, name="poscon-rerun-tick", daemon=True)
            self._ticker.start()
            self._off = False
        except Exception as e:  # never into the caller
            self._warn("init", f"Rerun streaming disabled: {type(e).__name__}: {e}")
            self._off = True

    # -- the hot path --------------------------------------------------------------------------

    def log_step(self, k: int, sigma: int | None, x0: Any, followers: Mapping[int, Mapping[str, Any]]) -> None:
        """Buffer step k (microseconds); a full block is handed off at once, others by the ticker."""
        if self._off:
            return
        try:
            with self._lock:  # uncontended except when the ticker hands the block off
                b = self._block
                r = b.n
                row = b.data[r]
                try:  # fast path: one copy of the step's vectors, in row layout order
                    parts = [x0]
                    for s in self._layout.slots:
                        f = followers[s.fid]
                        u = f.get("u")
                        if s.eta is None:
                            parts += (f["x"], f["w"], f["y"], self._nan_u[s.fid] if u is None else u)
                        else:
                            eta = f.get("eta")
                            parts += (f["x"], f["w"], f["y"], self._nan_eta[s.fid] if eta is None else eta,
                                      self._nan_u[s.fid] if u is None else u)
                    np.concatenate(parts, out=row)
                except ValueError:  # scalars for 1-vectors, or a wrong length: slot by slot
                    self._fill_slots(row, x0, followers)
                b.k[r] = k
                b.sigma[r] = -1 if sigma is None else sigma
                b.n = r + 1
                if b.n == self._cap:
                    self._submit_locked()
            self._steps += 1
        except Exception as e:
            self._bad_steps += 1
            self._warn("log_step", f"step {k} not streamed ({type(e).__name__}: {e}); "
                                   "later bad steps are counted in stats()")

    def _fill_slots(self, row: np.ndarray, x0: Any, followers: Mapping[int, Mapping[str, Any]]) -> None:
        """The slow path of log_step: numpy broadcasting checks every length (and raises)."""
        row[self._layout.x0] = x0
        for s in self._layout.slots:
            f = followers[s.fid]
            row[s.x] = f["x"]
            row[s.w] = f["w"]
            row[s.y] = f["y"]
            u = f.get("u")
            row[s.u] = math.nan if u is None else u
            if s.eta is not None:
                eta = f.get("eta")
                row[s.eta] = math.nan if eta is None else eta

    def mark_link(self, k: int, src: int, dst: int, state: str) -> None:
        """From step k on, the arc src -> dst (0 = leader) is ``state``: "ok" or "dropped".

        A dropped arc of the current graph leaves the graph's edges and is drawn in
        ``graph/dropped`` (red endpoints) with an event line, until it is marked "ok" again.
        """
        if self._off:
            return
        try:
            if state not in LINK_STATES:
                self._warn(f"link-state-{state}", f"mark_link: unknown state {state!r} "
                                                  f"(states: {', '.join(LINK_STATES)}); ignored")
                return
            with self._lock:
                self._block.links.append((int(k), int(src), int(dst), state))
        except Exception as e:
            self._warn("mark_link", f"mark_link failed: {type(e).__name__}: {e}")

    def _submit_locked(self) -> None:
        """Hand the current block to every channel (in order: the lock is held)."""
        b = self._block
        if b.n or b.links:
            self._block = _Block(self._cap, self._layout.width)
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
        """Send what is buffered, let every channel finish (files get their footer), within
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

    def stats(self) -> dict[str, Any]:
        """Counters for summary.json: steps buffered, steps rejected, and per channel what was sent,
        dropped (queue full) and whether it failed."""
        return {
            "steps": self._steps,
            "bad_steps": self._bad_steps,
            "channels": {ch.mode: ch.stats() for ch in self._channels},
        }

    def ready(self, timeout: float) -> bool:
        """Wait (at most ``timeout`` s) until every channel has opened its output or given up.

        Optional: ``log_step`` never needs it (steps logged before are queued). A caller with idle
        time before step 0 (a roll call) may call it so that the channels' start-up (``import
        rerun``, connecting, the blueprint) does not compete with the first steps for the GIL.
        """
        if self._off:
            return True
        deadline = time.monotonic() + timeout
        return all(ch.opened.wait(max(0.0, deadline - time.monotonic())) for ch in self._channels)

    @property
    def web_url(self) -> str | None:
        """The web viewer's URL in serve-web mode, once the channel has started it."""
        for ch in self._channels:
            if ch.mode == "serve-web":
                return ch.web_url
        return None


# ----------------------------------------------------------------------------------------------
# What every channel needs, computed once


@dataclass(frozen=True, eq=False)
class _Context:
    opts: RerunOptions
    sc: "Scenario"
    paths: EntityPaths
    layout: _Layout
    C0: np.ndarray
    arcs: tuple[tuple[tuple[int, int], ...], ...]
    """Per graph index: every arc in use, (sender, receiver), leader arcs (0, i) included."""
    graph_names: tuple[str, ...]
    info_markdown: str
    recording_id: str
    recording_name: str
    warn: _WarnOnce
    blueprint: Callable[[], Any] = field(repr=False)

    @staticmethod
    def build(opts: RerunOptions, sc: "Scenario", design: "Design | None", meta: dict[str, Any],
              layout: _Layout, warn: _WarnOnce) -> "_Context":
        paths = EntityPaths.for_ids(sc.ids)
        arcs = tuple(tuple(sorted(set(g.arcs) | {(0, i) for i in g.leader})) for g in sc.graphs)
        run_id = str(meta.get("run_id", meta.get("run id", "")) or "")
        return _Context(
            opts=opts, sc=sc, paths=paths, layout=layout, C0=np.asarray(sc.leader.C, dtype=float),
            arcs=arcs, graph_names=tuple(g.name for g in sc.graphs),
            info_markdown=_info_markdown(sc, design, meta),
            recording_id=opts.recording_id or uuid.uuid4().hex,
            recording_name=f"{sc.name} {run_id}".strip(),
            warn=warn, blueprint=lambda: build_blueprint(sc, paths),
        )


def _info_markdown(sc: "Scenario", design: "Design | None", meta: dict[str, Any]) -> str:
    mu = design.mu if design is not None else sc.mu
    lines = [
        f"# {sc.name}",
        "",
        sc.description or "",
        "",
        f"- followers: N = {sc.N} (ids {', '.join(map(str, sc.ids))}), leader n0 = {sc.leader.n}, q = {sc.leader.q}",
        f"- controller: {design.controller if design is not None else sc.controller} feedback",
        f"- mu = {mu:.6g}" if isinstance(mu, (int, float)) else f"- mu = {mu}",
        f"- graphs: {', '.join(g.name for g in sc.graphs)}; switching {sc.switching.kind}, "
        f"dwell {sc.switching.dwell}, order {', '.join(sc.switching.order)}",
        f"- steps: {meta.get('steps', sc.steps)}",
    ]
    if design is not None:
        src = sorted({g.source for g in design.followers.values()})
        lines.append(f"- gains: {', '.join(src)} (method {design.method})")
    for key, val in meta.items():
        if key == "steps":
            continue
        if isinstance(val, dict) and isinstance(val.get("checks"), list):  # CheckReport.to_json()
            lines += _checks_markdown(val)
        elif isinstance(val, (dict, list, tuple)):
            lines += [f"- {key}:", "", "```json", json.dumps(val, indent=2, default=str), "```", ""]
        else:
            lines.append(f"- {key}: {val}")
    return "\n".join(lines) + "\n"


def _checks_markdown(report: dict[str, Any]) -> list[str]:
    """``poscon check``'s JSON report as a few lines: the verdict, then every failed check."""
    checks = [c for c in report["checks"] if isinstance(c, dict)]
    failed = [c for c in checks if not c.get("passed", True)]
    ok = report.get("ok", not failed)
    lines = [f"- checks: {'OK' if ok else 'FAILED'}, {len(checks) - len(failed)} of {len(checks)} passed"
             + ("; not passed (informational ones say so):" if failed else "")]
    for c in failed:
        who = "" if c.get("agent") is None else (" leader" if c["agent"] == 0 else f" follower {c['agent']}")
        where = f" graph {c['graph']}" if c.get("graph") else ""
        val = "" if c.get("value") is None else f" (value {c['value']:.6g})"
        lines.append(f"    - {c.get('id')}{who}{where}{val}: {c.get('detail', '')}")
    return lines


# ----------------------------------------------------------------------------------------------
# Channels: one background thread and one RecordingStream per output


class _Channel:
    """One output (file, viewer, spawned viewer, web server) and the thread that feeds it."""

    def __init__(self, mode: str, ctx: _Context) -> None:
        self.mode = mode
        self.ctx = ctx
        self._q: queue.Queue[Any] = queue.Queue()
        self._max = ctx.opts.max_pending
        self._thread = threading.Thread(target=self._run, name=f"poscon-rerun-{mode}", daemon=True)
        self._dropped_steps = 0
        self._sent_steps = 0
        self._failed_steps = 0
        self._unsent_steps = 0
        """connect: steps that passed while no viewer was listening (before it attached)."""
        self._waiting = False
        """connect: no viewer was listening; attach when one appears."""
        self._failed: str | None = None
        """Why the channel stopped streaming (could not open, or a send raised)."""
        self._lost: str | None = None
        """A live viewer that went away or never answered: what rerun said at the final flush."""
        self.web_url: str | None = None
        self._keep: Any = None
        self.opened = threading.Event()
        """Set once the output is open (or failed to open)."""
        # state carried from block to block
        self._sigma_last: int | None = None
        """sigma of the last step received (for change detection across blocks)."""
        self._sigma_shown: int | None = None
        """sigma of the graph last drawn (link events redraw it)."""
        self._had_dropped = False
        self._dropped: set[tuple[int, int]] = set()
        self._event_lines = 0

    # -- caller side (cheap) --

    def start(self) -> None:
        self._thread.start()

    def offer(self, b: _Block) -> None:
        if self._failed is not None:
            return
        if self._q.qsize() >= self._max:
            self._dropped_steps += b.n
            self.ctx.warn(f"drop-{self.mode}", f"{self.mode}: Rerun cannot keep up; dropping steps "
                                               "from this stream (counted in stats())")
            return
        self._q.put_nowait(b)

    def stop(self) -> None:
        self._q.put_nowait(_STOP)

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def stats(self) -> dict[str, Any]:
        return {"sent_steps": self._sent_steps, "dropped_steps": self._dropped_steps,
                "failed_steps": self._failed_steps, "unsent_steps": self._unsent_steps,
                "failed": self._failed, "lost": self._lost}

    # -- channel thread --

    def _run(self) -> None:
        rec = None
        failures = 0
        try:
            if self.mode == "connect" and not _port_open(self.ctx.opts.url):
                # Nobody listens: do not open a gRPC sink now. rerun would keep it trying to
                # connect and, at exit, hold the process for 5 s more; attach when a viewer appears.
                self._waiting = True
                self.ctx.warn("connect-absent", f"connect: no Rerun viewer is listening at {self.ctx.opts.url} "
                                                "(start one with `rerun`); the run goes on, and the stream "
                                                "starts if a viewer appears")
            else:
                rec = self._open()
        except Exception as e:
            self._fail(f"could not start ({type(e).__name__}: {e}); nothing is streamed there")
        finally:
            self.opened.set()
        next_probe = 0.0
        while True:
            item = self._q.get()
            if item is _STOP:
                break
            if rec is None and self._waiting and self._failed is None and time.monotonic() >= next_probe:
                next_probe = time.monotonic() + ATTACH_PROBE_INTERVAL
                if _port_open(self.ctx.opts.url):
                    try:
                        rec = self._open()
                        self._waiting = False
                        self._sigma_last = None  # draw the current graph at the first step sent
                    except Exception as e:
                        self._fail(f"could not attach ({type(e).__name__}: {e}); nothing is streamed there")
            if rec is None:
                if self._waiting:
                    self._unsent_steps += item.n
                    for (_, src, dst, state) in item.links:  # keep the link state for a late viewer
                        (self._dropped.add if state == "dropped" else self._dropped.discard)((src, dst))
                continue
            try:
                self._send_block(rec, item)
                self._sent_steps += item.n
                failures = 0
            except Exception as e:
                failures += 1
                self._failed_steps += item.n
                self.ctx.warn(f"block-{self.mode}", f"{self.mode}: steps {int(item.k[0]) if item.n else '-'}.. "
                                                    f"not streamed ({type(e).__name__}: {e})")
                if failures >= MAX_BLOCK_FAILURES:
                    self._fail(f"streaming stopped after {failures} failed blocks in a row ({e})")
                    rec = None
        if rec is not None:
            self._finish(rec)

    def _fail(self, msg: str) -> None:
        self._failed = msg
        self.ctx.warn(f"fail-{self.mode}", f"{self.mode}: {msg}")

    def _open(self) -> Any:
        import rerun as rr

        ctx, opts = self.ctx, self.ctx.opts
        rec = rr.RecordingStream(opts.application_id, recording_id=ctx.recording_id)
        if self.mode == "save":
            assert opts.save_path is not None
            opts.save_path.parent.mkdir(parents=True, exist_ok=True)
            rec.set_sinks(rr.FileSink(str(opts.save_path)))
        elif self.mode == "connect":
            rec.set_sinks(rr.GrpcSink(opts.url))
        elif self.mode == "spawn":
            if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                raise RuntimeError("no display (DISPLAY/WAYLAND_DISPLAY unset); use --rerun serve-web "
                                   "or --rerun connect to a viewer elsewhere")
            exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
            rr.spawn(port=opts.spawn_port, connect=False, executable_path=exe, recording=rec)
            url = f"rerun+http://127.0.0.1:{opts.spawn_port}/proxy"
            if not _port_open(url):  # rr.spawn gives up silently after ~10 s
                raise RuntimeError(f"the viewer did not start listening on port {opts.spawn_port} "
                                   "(is there a usable display?)")
            rec.set_sinks(rr.GrpcSink(url))
        elif self.mode == "serve-web":
            server = rr.GrpcServerSink(port=opts.grpc_port)
            rec.set_sinks(server)
            host = socket.gethostname() or "localhost"
            grpc_url = f"rerun+http://{host}:{opts.grpc_port}/proxy"
            rr.serve_web_viewer(web_port=opts.web_port, open_browser=False, connect_to=server.uri)
            self.web_url = f"http://{host}:{opts.web_port}/?url={quote(grpc_url, safe='')}"
            print(f"poscon: Rerun web viewer at {self.web_url}\n"
                  f"        (on this machine: http://localhost:{opts.web_port}/?url="
                  f"{quote(f'rerun+http://localhost:{opts.grpc_port}/proxy', safe='')})",
                  file=sys.stderr, flush=True)
        else:  # pragma: no cover - modes are validated
            raise RuntimeError(f"unknown mode {self.mode}")
        rec.send_blueprint(ctx.blueprint(), make_active=True, make_default=True)
        if ctx.recording_name:
            rec.send_recording_name(ctx.recording_name)
        self._send_static(rec, rr)
        return rec

    def _finish(self, rec: Any) -> None:
        try:
            rec.flush(timeout_sec=5.0)
        except Exception as e:
            if self.mode != "save":
                self._lost = str(e)
                self.ctx.warn(f"lost-{self.mode}", f"{self.mode}: the viewer went away or never "
                                                   f"answered ({e}); its stream is incomplete")
            else:
                self._fail(f"flush failed: {e}")
        if self.mode == "serve-web":
            # the gRPC server lives as long as its RecordingStream: keep it for late browsers
            # until the process ends (``poscon replay`` waits for Ctrl-C)
            self._keep = rec
            return
        try:
            rec.disconnect()  # finalizes files: writes the footer
        except Exception as e:
            self._fail(f"disconnect failed: {e}")

    # -- what is sent --

    def _send_static(self, rec: Any, rr: Any) -> None:
        ctx, p, sc = self.ctx, self.ctx.paths, self.ctx.sc
        rec.log(p.info, rr.TextDocument(ctx.info_markdown, media_type="text/markdown"), static=True)
        n0, q = sc.leader.n, sc.leader.q
        rec.log(p.x0, rr.SeriesLines(names=[f"x0[{j + 1}]" for j in range(n0)]), static=True)
        rec.log(p.y0, rr.SeriesLines(names=[_idx("y0", j, q) for j in range(q)],
                                     colors=[LEADER_COLOR] * q, widths=[1.5] * q), static=True)
        for j, f in enumerate(sc.followers):
            fp, c, i = p.followers[f.id], follower_color(j), f.id
            rec.log(fp.x, rr.SeriesLines(names=[f"x{i}[{a + 1}]" for a in range(f.n)]), static=True)
            rec.log(fp.w, rr.SeriesLines(names=[f"w{i}[{a + 1}]" for a in range(n0)]), static=True)
            rec.log(fp.y, rr.SeriesLines(names=[_idx(f"y{i}", a, q) for a in range(q)], colors=[c] * q),
                    static=True)
            rec.log(fp.e, rr.SeriesLines(names=[_idx(f"e{i}", a, q) for a in range(q)], colors=[c] * q),
                    static=True)
            rec.log(fp.observer_error, rr.SeriesLines(names=[f"‖w̃{i}‖"], colors=[c]), static=True)
            rec.log(fp.min_x, rr.SeriesLines(names=[f"min x{i}"], colors=[c]), static=True)
            rec.log(fp.negative, rr.SeriesPoints(names=[f"negative entry, follower {i}"],
                                                 colors=[NEGATIVE_COLOR], markers=["cross"],
                                                 marker_sizes=[6.0]), static=True)
            rec.log(fp.u, rr.SeriesLines(names=[f"u{i}[{a + 1}]" for a in range(f.m)]), static=True)
            if sc.controller == "output":
                rec.log(fp.eta, rr.SeriesLines(names=[f"η{i}[{a + 1}]" for a in range(f.n)]), static=True)
        ids = [LEADER] + [str(i) for i in sc.ids]
        pos = node_positions(sc.ids)
        rec.log(p.graph, rr.GraphNodes(
            node_ids=ids, labels=["leader"] + [str(i) for i in sc.ids],
            colors=[LEADER_COLOR] + [follower_color(j) for j in range(sc.N)],
            positions=[pos[n] for n in ids], radii=[10.0] * len(ids)), static=True)
        rec.log(p.graph, rr.GraphEdges.from_fields(graph_type="directed"), static=True)
        rec.log(p.dropped, rr.GraphEdges.from_fields(graph_type="directed"), static=True)
        rec.log(p.dropped, rr.GraphNodes.from_fields(show_labels=False), static=True)

    def _send_block(self, rec: Any, b: _Block) -> None:
        """One block: every full-row scalar entity in one record batch (one native call per block,
        3x cheaper than one ``send_columns`` per entity), the sparse ones with ``send_columns``."""
        import rerun as rr

        n = b.n
        ctx, p, L = self.ctx, self.ctx.paths, self.ctx.layout
        k = b.k[:n]
        D = b.data[:n]
        events: list[tuple[int, str, str]] = []  # (k, level, text)
        if n:
            full: list[tuple[str, np.ndarray]] = []  # (entity, (n, d)) with a value at every row

            def sparse(path: str, values: np.ndarray, rows: np.ndarray) -> None:
                rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, sequence=k[rows])],
                                 columns=rr.Scalars.columns(scalars=values[rows]))

            def maybe_full(path: str, values: np.ndarray) -> None:
                ok = np.isfinite(values).all(axis=1)
                if ok.all():
                    full.append((path, values))
                elif ok.any():
                    sparse(path, values, np.flatnonzero(ok))

            x0 = D[:, L.x0]
            # einsum, not BLAS: a BLAS call here wakes OpenBLAS's worker threads, which then
            # spin for a while (measured: 20 us/step of CPU stolen from the run at 2,500 steps/s)
            y0 = np.einsum("kj,qj->kq", x0, ctx.C0)
            full += [(p.x0, x0), (p.y0, y0)]
            for s in L.slots:
                fp = p.followers[s.fid]
                x, w, y = D[:, s.x], D[:, s.w], D[:, s.y]
                full += [(fp.x, x), (fp.w, w), (fp.y, y), (fp.e, y - y0),
                         (fp.observer_error, np.linalg.norm(x0 - w, axis=1)[:, None]),
                         (fp.min_x, x.min(axis=1)[:, None])]
                maybe_full(fp.u, D[:, s.u])
                parts = [("x", x), ("w", w)]
                if s.eta is not None:
                    eta = D[:, s.eta]
                    maybe_full(fp.eta, eta)
                    parts.append(("η", np.where(np.isfinite(eta), eta, 0.0)))
                lows = np.concatenate([a for _, a in parts], axis=1).min(axis=1)
                neg = np.flatnonzero(lows < -POSITIVITY_TOL)
                if neg.size:
                    sparse(fp.negative, lows[:, None], neg)
                    for r in neg:
                        events.append((int(k[r]), "WARN", _negative_text(int(k[r]), s.fid, parts, r)))
            rr.send_record_batch(_scalar_batch(k, full), recording=rec, index=TIMELINE)
        self._graph_changes(rec, rr, b, events)
        if events:
            self._send_events(rec, rr, events)

    def _graph_changes(self, rec: Any, rr: Any, b: _Block, events: list[tuple[int, str, str]]) -> None:
        """Log the edges at every step where sigma or a link state changes (in step order)."""
        ctx = self.ctx
        changes: list[tuple[int, int, Any]] = []  # (k, order, payload); order 0 = sigma, 1 = link
        sg = b.sigma[:b.n]
        valid = sg >= 0
        bad = sg >= len(ctx.arcs)
        if bad.any():
            ctx.warn("sigma", f"graph index {int(sg[bad][0])} at step {int(b.k[:b.n][bad][0])} is not one "
                              f"of the scenario's {len(ctx.arcs)} graphs; such steps are not drawn")
            valid &= ~bad
        vs, vk = sg[valid], b.k[:b.n][valid]
        if vs.size:
            prev = np.empty_like(vs)
            prev[0] = -2 if self._sigma_last is None else self._sigma_last
            prev[1:] = vs[:-1]
            for r in np.flatnonzero(vs != prev):
                changes.append((int(vk[r]), 0, int(vs[r])))
            self._sigma_last = int(vs[-1])
        for (kk, src, dst, state) in b.links:
            changes.append((kk, 1, (src, dst, state)))
        if not changes:
            return
        changes.sort(key=lambda c: (c[0], c[1]))
        ks: list[int] = []
        edges: list[list[tuple[str, str]]] = []
        dnodes: list[list[str]] = []
        dedges: list[list[tuple[str, str]]] = []
        cur = self._sigma_shown
        for kk, kind, payload in changes:
            if kind == 0:
                cur = payload
                events.append((kk, "INFO", f"step {kk}: graph {ctx.graph_names[cur]} (σ = {cur})"))
            else:
                src, dst, state = payload
                if state == "dropped":
                    self._dropped.add((src, dst))
                else:
                    self._dropped.discard((src, dst))
                events.append((kk, "WARN" if state == "dropped" else "INFO",
                               f"step {kk}: link {src} → {dst} {state}"))
            if cur is None:
                continue
            arcs = ctx.arcs[cur]
            live = [(str(a), str(c)) for a, c in arcs if (a, c) not in self._dropped]
            gone = [(str(a), str(c)) for a, c in arcs if (a, c) in self._dropped]
            if ks and ks[-1] == kk:
                edges[-1], dedges[-1] = live, gone
                dnodes[-1] = sorted({n for e in gone for n in e})
            else:
                ks.append(kk)
                edges.append(live)
                dedges.append(gone)
                dnodes.append(sorted({n for e in gone for n in e}))
        self._sigma_shown = cur
        if not ks:
            return
        idx = [rr.TimeColumn(TIMELINE, sequence=ks)]
        rr.send_record_batch(_edges_batch(ctx.paths.graph, ks, edges), recording=rec, index=TIMELINE)
        # graph/dropped: the dropped arcs and, drawn over the graph's nodes, their red endpoints
        if self._dropped or any(dedges) or self._had_dropped:
            self._had_dropped = True
            pos = node_positions(ctx.sc.ids)
            fl = [e for es in dedges for e in es]
            nl = [nd for ns in dnodes for nd in ns]
            rec.send_columns(ctx.paths.dropped, indexes=idx, columns=[
                *rr.GraphEdges.columns(edges=fl).partition([len(es) for es in dedges]),
                *rr.GraphNodes.columns(node_ids=nl, positions=[pos[nd] for nd in nl],
                                       colors=[DROPPED_COLOR] * len(nl), radii=[5.0] * len(nl),
                                       ).partition([len(ns) for ns in dnodes]),
            ])

    def _send_events(self, rec: Any, rr: Any, events: list[tuple[int, str, str]]) -> None:
        events.sort(key=lambda e: e[0])
        keep: list[tuple[int, str, str]] = []
        for ev in events:
            if ev[1] == "WARN" and ev[2].split(": ", 2)[-1].startswith("negative"):
                self._event_lines += 1
                if self._event_lines > MAX_EVENT_LINES:
                    if self._event_lines == MAX_EVENT_LINES + 1:
                        keep.append((ev[0], "WARN", f"step {ev[0]}: more than {MAX_EVENT_LINES} "
                                                    "negative-entry events; further ones are only "
                                                    "marked in the positivity plot"))
                    continue
            keep.append(ev)
        if not keep:
            return
        rec.send_columns(self.ctx.paths.events, indexes=[rr.TimeColumn(TIMELINE, sequence=[e[0] for e in keep])],
                         columns=rr.TextLog.columns(text=[e[2] for e in keep], level=[e[1] for e in keep]))


_SCALAR_META = {b"rerun:archetype": b"rerun.archetypes.Scalars", b"rerun:component": b"Scalars:scalars",
                b"rerun:component_type": b"rerun.components.Scalar", b"rerun:kind": b"data"}


def _scalar_batch(k: np.ndarray, columns: Sequence[tuple[str, np.ndarray]]) -> Any:
    """One Arrow record batch: the ``step`` index and, per entity, a ``Scalars:scalars`` column
    of list<float64> (row r = the d values of step k[r]), tagged as ``rr.Scalars`` would tag it."""
    import pyarrow as pa

    n = len(k)
    offsets: dict[int, Any] = {}
    fields = [pa.field(TIMELINE, pa.int64())]
    arrays = [pa.array(k, type=pa.int64())]
    for path, v in columns:
        d = v.shape[1]
        if d not in offsets:
            offsets[d] = pa.array(np.arange(0, n * d + 1, d, dtype=np.int32))
        arr = pa.ListArray.from_arrays(offsets[d], pa.array(np.ascontiguousarray(v, dtype=np.float64).reshape(-1)))
        fields.append(pa.field(f"/{path}:Scalars:scalars", arr.type,
                               metadata={b"rerun:entity_path": f"/{path}".encode(), **_SCALAR_META}))
        arrays.append(arr)
    return pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))


def _edges_batch(path: str, ks: Sequence[int], edges: Sequence[Sequence[tuple[str, str]]]) -> Any:
    """``GraphEdges:edges`` rows at steps ``ks`` as one record batch (what ``rr.GraphEdges`` would
    send, built by pyarrow in C instead of one Python object per edge)."""
    import pyarrow as pa

    pair = pa.struct([pa.field("first", pa.string(), nullable=False),
                      pa.field("second", pa.string(), nullable=False)])
    arr = pa.array([[{"first": a, "second": b} for a, b in es] for es in edges], type=pa.list_(pair))
    meta = {b"rerun:entity_path": f"/{path}".encode(), b"rerun:archetype": b"rerun.archetypes.GraphEdges",
            b"rerun:component": b"GraphEdges:edges", b"rerun:component_type": b"rerun.components.GraphEdge",
            b"rerun:kind": b"data"}
    schema = pa.schema([pa.field(TIMELINE, pa.int64()), pa.field(f"/{path}:GraphEdges:edges", arr.type, metadata=meta)])
    return pa.RecordBatch.from_arrays([pa.array(ks, type=pa.int64()), arr], schema=schema)


def _idx(name: str, j: int, q: int) -> str:
    return name if q == 1 else f"{name}[{j + 1}]"


def _negative_text(k: int, fid: int, parts: Sequence[tuple[str, np.ndarray]], r: int) -> str:
    bad = []
    for name, a in parts:
        for j in np.flatnonzero(a[r] < -POSITIVITY_TOL):
            bad.append(f"{name}{fid}[{j + 1}] = {a[r, j]:.3e}")
    more = f" (+{len(bad) - 4} more)" if len(bad) > 4 else ""
    return f"step {k}: follower {fid}: negative entries " + ", ".join(bad[:4]) + more


def viewer_listening(url: str, timeout: float = 0.5) -> bool:
    """Is anything listening at a rerun URL's host:port? (A hint: it may still not be a viewer.)"""
    return _port_open(url, timeout)


def _port_open(url: str, timeout: float = 0.5) -> bool:
    """Is anything listening at the URL's host:port? (A hint for the warning only.)"""
    try:
        rest = url.split("://", 1)[1].split("/", 1)[0]
        host, _, port = rest.rpartition(":")
        host = host.strip("[]") or "127.0.0.1"
        with socket.create_connection((host, int(port or 9876)), timeout=timeout):
            return True
    except (OSError, ValueError, IndexError):
        return False
