"""One output of a sink (the file, a viewer, a spawned viewer, a web server): its thread and its connection.

A ``Channel`` owns one ``RecordingStream`` (the channels of a sink share the recording id), opens
it in its own thread (``import rerun``, connecting and spawning never hold up the run), takes blocks
from a bounded queue and sends them through its ``Encoder``, and finishes the stream at the end (a
file gets its footer). Nothing here raises into the sink: a failure is logged once (logger
``poscon.rerun``) and the channel carries on or goes quiet; ``failure()`` says whether the output's
product, a file, is missing or incomplete.

"connect" with no viewer listening opens no gRPC sink (rerun would keep a never-connected one trying
for 5 s, and hold the process that long at exit): it checks every ``ATTACH_PROBE_INTERVAL`` and
attaches when a viewer appears, from that step on.
"""

from __future__ import annotations

import logging
import os
import queue
import shutil
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable
from urllib.parse import quote

from poscon.coordinator.viz.encoding import Block, Encoder, RunView
from poscon.coordinator.viz.options import LOCALHOST, RerunOptions, grpc_url, url_address

log = logging.getLogger("poscon.rerun")

MAX_BLOCK_FAILURES = 3
"""A channel gives up after this many blocks in a row failed to send."""
ATTACH_PROBE_INTERVAL = 1.0
"""connect with no viewer listening: seconds between checks whether one has appeared."""
FLUSH_TIMEOUT = 5.0
"""Seconds a channel's final flush may take (rerun's own connect attempt gives up after 5 s)."""
PRODUCT_MODES = ("save",)
"""Outputs that make something the run leaves behind: their failure is the user's error. The
others are live views, which never slow or fail a run: their failure is a warning."""

_STOP = object()


class WarnOnce:
    """warn(key, message): a warning on logger ``poscon.rerun``, once per key."""

    def __init__(self) -> None:
        self._seen: set[str] = set()
        self._lock = threading.Lock()

    def __call__(self, key: str, msg: str) -> None:
        with self._lock:
            if key in self._seen:
                return
            self._seen.add(key)
        log.warning("poscon rerun: %s", msg)


def viewer_listening(url: str, timeout: float = 0.5) -> bool:
    """Is anything listening at a rerun URL's host:port? (A hint: it may still not be a viewer.)"""
    try:
        with socket.create_connection(url_address(url), timeout=timeout):
            return True
    except (OSError, ValueError, IndexError):
        return False


def display_missing() -> bool:
    """On Linux a viewer window needs an X11 or Wayland display, named by the environment."""
    return sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class Channel:
    """One output and the thread that feeds it."""

    def __init__(self, mode: str, opts: RerunOptions, view: RunView, *, recording_id: str,
                 recording_name: str, blueprint: Callable[[], Any], warn: WarnOnce) -> None:
        self.mode = mode
        self.opts = opts
        self.encoder = Encoder(view, warn)
        self._recording_id = recording_id
        self._recording_name = recording_name
        self._blueprint = blueprint
        self._warn = warn
        self._q: queue.Queue[Any] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=f"poscon-rerun-{mode}", daemon=True)
        self._dropped_steps = 0
        self._sent_steps = 0
        self._failed_steps = 0
        self._unsent_steps = 0
        """connect: steps that passed while no viewer was listening (before it attached)."""
        self._waiting = False
        """connect: no viewer was listening; attach when one appears."""
        self._failed: str | None = None
        """Why the channel stopped streaming (could not open, or sends kept failing)."""
        self._lost: str | None = None
        """A live viewer that went away or never answered: what rerun said at the final flush."""
        self._finished = False
        """The thread ran to its end (a file: footer written, or the failure recorded)."""
        self.web_url: str | None = None
        self._keep: Any = None
        self.opened = threading.Event()
        """Set once the output is open (or failed to open)."""

    @property
    def target(self) -> str:
        """The output named for a user: ``save (runs/x/run.rrd)``, ``connect (URL)``, ``spawn``."""
        if self.mode == "save":
            return f"save ({self.opts.save_path})"
        return f"connect ({self.opts.url})" if self.mode == "connect" else self.mode

    # -- caller side (cheap) --

    def start(self) -> None:
        self._thread.start()

    def offer(self, b: Block) -> None:
        if self._failed is not None:
            return
        if self._q.qsize() >= self.opts.max_pending:
            self._dropped_steps += b.n
            self._warn(f"drop-{self.mode}", f"{self.mode}: Rerun cannot keep up; dropping steps "
                                            "from this stream (counted in stats())")
            return
        self._q.put_nowait(b)

    def backlog(self) -> int:
        """Blocks queued, not yet sent."""
        return self._q.qsize()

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

    def failure(self) -> str | None:
        """Why this output's product is missing or incomplete (after ``stop`` and ``join``); None
        when it is complete, and always for a live view."""
        if self.mode not in PRODUCT_MODES:
            return None
        why = []
        if self._failed is not None:
            why.append(self._failed)
        if self._dropped_steps:
            why.append(f"{self._dropped_steps} steps dropped (Rerun could not keep up)")
        if self._failed_steps and self._failed is None:
            why.append(f"{self._failed_steps} steps failed to send")
        if not self._finished:
            why.append("did not finish in time: the file may lack its end")
        return f"{self.target}: " + "; ".join(why) if why else None

    # -- channel thread --

    def _run(self) -> None:
        try:
            self._stream()
        finally:
            self._finished = True

    def _stream(self) -> None:
        rec = None
        failures = 0
        try:
            if self.mode == "connect" and not viewer_listening(self.opts.url):
                self._waiting = True
                self._warn("connect-absent", f"connect: no Rerun viewer is listening at {self.opts.url} "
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
                if viewer_listening(self.opts.url):
                    try:
                        rec = self._open()
                        self._waiting = False
                        self.encoder.restart()
                    except Exception as e:
                        self._fail(f"could not attach ({type(e).__name__}: {e}); nothing is streamed there")
            if rec is None:
                if self._waiting:
                    self._unsent_steps += item.n
                    self.encoder.skip(item)
                continue
            try:
                self.encoder.send_block(rec, item)
                self._sent_steps += item.n
                failures = 0
            except Exception as e:
                failures += 1
                self._failed_steps += item.n
                self._warn(f"block-{self.mode}", f"{self.mode}: steps {item.first if item.n else '-'}.. "
                                                 f"not streamed ({type(e).__name__}: {e})")
                if failures >= MAX_BLOCK_FAILURES:
                    self._fail(f"streaming stopped after {failures} failed blocks in a row ({e})")
                    rec = None
        if rec is not None:
            self._finish(rec)

    def _fail(self, msg: str) -> None:
        self._failed = msg
        self._warn(f"fail-{self.mode}", f"{self.mode}: {msg}")

    def _open(self) -> Any:
        import rerun as rr

        opts = self.opts
        rec = rr.RecordingStream(opts.application_id, recording_id=self._recording_id)
        if self.mode == "save":
            assert opts.save_path is not None
            opts.save_path.parent.mkdir(parents=True, exist_ok=True)
            rec.set_sinks(rr.FileSink(str(opts.save_path)))
        elif self.mode == "connect":
            rec.set_sinks(rr.GrpcSink(opts.url))
        elif self.mode == "spawn":
            if display_missing():
                raise RuntimeError("no display (DISPLAY/WAYLAND_DISPLAY unset); use --rerun serve-web "
                                   "or --rerun connect to a viewer elsewhere")
            exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
            rr.spawn(port=opts.spawn_port, connect=False, executable_path=exe, recording=rec)
            url = grpc_url(LOCALHOST, opts.spawn_port)
            if not viewer_listening(url):  # rr.spawn gives up silently after ~10 s
                raise RuntimeError(f"the viewer did not start listening on port {opts.spawn_port} "
                                   "(is there a usable display?)")
            rec.set_sinks(rr.GrpcSink(url))
        elif self.mode == "serve-web":
            server = rr.GrpcServerSink(port=opts.grpc_port)
            rec.set_sinks(server)
            rr.serve_web_viewer(web_port=opts.web_port, open_browser=False, connect_to=server.uri)
            host = socket.gethostname() or "localhost"
            self.web_url = web_viewer_url(host, opts.web_port, opts.grpc_port)
            print(f"poscon: Rerun web viewer at {self.web_url}\n"
                  f"        (on this machine: {web_viewer_url('localhost', opts.web_port, opts.grpc_port)})",
                  file=sys.stderr, flush=True)
        else:  # pragma: no cover - modes are validated
            raise RuntimeError(f"unknown mode {self.mode}")
        rec.send_blueprint(self._blueprint(), make_active=True, make_default=True)
        if self._recording_name:
            rec.send_recording_name(self._recording_name)
        self.encoder.send_static(rec)
        return rec

    def _finish(self, rec: Any) -> None:
        try:
            rec.flush(timeout_sec=FLUSH_TIMEOUT)
        except Exception as e:
            if self.mode in PRODUCT_MODES:
                self._fail(f"flush failed: {e}")
            else:
                self._lost = str(e)
                self._warn(f"lost-{self.mode}", f"{self.mode}: the viewer went away or never "
                                                f"answered ({e}); its stream is incomplete")
        if self.mode == "serve-web":
            # the gRPC server lives as long as its RecordingStream: keep it for late browsers
            # until the process ends (``poscon replay`` waits for Ctrl-C)
            self._keep = rec
            return
        try:
            rec.disconnect()  # finalizes files: writes the footer
        except Exception as e:
            self._fail(f"disconnect failed: {e}")


def web_viewer_url(host: str, web_port: int, grpc_port: int) -> str:
    """The page of the web viewer on ``host``, reading the gRPC server on the same host."""
    return f"http://{host}:{web_port}/?url={quote(grpc_url(host, grpc_port), safe='')}"
