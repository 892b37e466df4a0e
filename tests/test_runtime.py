"""The distributed runtime for real: OS processes, Zenoh sessions on loopback, signals.

Every test cleans up in ``finally`` (terminate, then kill) and checks that no process of its run
is left; every wait is bounded. Ports are free ports picked per test (the launcher picks its own),
and each run has a unique run id, so these tests can run side by side with anything else.
"""

from __future__ import annotations

import json
import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from poscon.shared.model.gains import read_design, write_design
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import ObserverState
from poscon.shared.record.trajectory import load_trajectory
from poscon.shared.model.dump import dumps_scenario
from poscon.shared.model.load import load_scenario
from poscon.shared.sim.simulator import simulate
from tests.benchmarks.bench_runtime import (FOLLOWER_ANON_TARGET_MB, FOLLOWER_PEAK_RSS_TARGET_MB,
                                            FOLLOWER_PSS_TARGET_MB)
from tests.conftest import hand_design

pytestmark = pytest.mark.slow

PY = sys.executable
CLI = [PY, "-m", "poscon.coordinator.cli"]
WAIT = 60.0
"""Bound on any single wait in these tests, seconds."""

PROBE = """
import json, sys
from poscon.coordinator.cli import main
rc = main(sys.argv[1:])
heavy = sorted({m.split('.')[0] for m in sys.modules} & {'cvxpy', 'scipy', 'rerun', 'matplotlib'})
st = {l.split(':')[0]: int(l.split()[1]) for l in open('/proc/self/status') if l.startswith(('VmHWM', 'RssAnon', 'RssFile'))}
pss = sum(int(l.split()[1]) for l in open('/proc/self/smaps_rollup') if l.startswith('Pss:'))
import os
print(json.dumps({"rc": rc, "heavy": heavy, "peak_rss_mb": st['VmHWM'] / 1024, "anon_mb": st['RssAnon'] / 1024,
                  "file_mb": st['RssFile'] / 1024, "pss_mb": pss / 1024, "sched": os.sched_getscheduler(0)}))
"""
"""A real follower process that reports, at its exit, which heavy modules it imported, its memory
and its scheduling policy."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_processes(run_id: str) -> list[int]:
    """PIDs of live processes whose command line names ``run_id``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                cmd = (d / "cmdline").read_bytes()
                state = (d / "stat").read_text().split()[2]
            except OSError:
                continue
            if run_id.encode() in cmd and state != "Z":
                out.append(int(d.name))
    return out


def kill_run(launcher: subprocess.Popen, run_id: str) -> None:
    """The way out of a test that started ``poscon run``: nothing of the run is left."""
    if launcher.poll() is None:
        launcher.kill()
        launcher.wait(timeout=5)
    for pid in run_processes(run_id):
        os.kill(pid, signal.SIGKILL)


def wait_gone(run_id: str, timeout: float) -> list[int]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        left = run_processes(run_id)
        if not left:
            return []
        time.sleep(0.05)  # polling the OS process table, not synchronizing with the run
    return run_processes(run_id)


def assert_same_record(a: Path, b: Path) -> None:
    """Two run directories hold the same trajectory.npz: every array, bit for bit."""
    x, y = np.load(a / "trajectory.npz"), np.load(b / "trajectory.npz")
    assert set(x.files) == set(y.files)
    for k in x.files:
        np.testing.assert_array_equal(x[k], y[k], err_msg=k, strict=True)


def assert_exact(run_dir: Path, sc, seed=None) -> None:
    """The run's trajectory.npz equals the simulator's, every array bit for bit."""
    traj = load_trajectory(run_dir)
    design = read_design(run_dir / "design.json", sc)
    ref = simulate(sc, design, steps=traj.steps, seed=seed).arrays()
    got = traj.arrays()
    assert set(got) == set(ref)
    for key, v in ref.items():
        np.testing.assert_array_equal(got[key], v, err_msg=key, strict=True)


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


class Procs:
    """Clock, leader and followers started by hand (as on several hosts), cleaned up for sure."""

    def __init__(self, tmp: Path, sc, scenario_arg: str, T: int, *, run_id: str | None = None, window: int = 16,
                 deadline: float = 2.0, connect: str | None = None, probe: frozenset[int | str] = frozenset()) -> None:
        self.tmp, self.sc, self.arg, self.T = tmp, sc, scenario_arg, T
        self.run_id = run_id or "t" + uuid.uuid4().hex[:10]
        self.window, self.deadline, self.connect, self.probe = window, deadline, connect, probe
        self.out = tmp / f"run-{self.run_id}"
        self.design = tmp / f"design-{self.run_id}.json"
        write_design(hand_design(sc, float(sc.mu) if sc.mu != "auto" else 0.3), self.design)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen] = {}

    def common(self) -> list[str]:
        return ["--steps", str(self.T), "--run-id", self.run_id, "--deadline", str(self.deadline)]

    def start(self) -> None:
        head = [PY, "-c", PROBE] if "clock" in self.probe else CLI
        argv = head + ["clock", self.arg, "--design", str(self.design), "--out", str(self.out), "--window",
                      str(self.window), "--listen", self.endpoint, "--progress", "--rerun", "off", "--startup-timeout", "20",
                      *self.common()]
        if self.connect:
            argv += ["--connect", self.connect]
        self.clock = self.procs["clock"] = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        line = self.clock_line(WAIT)
        assert line and line.startswith("listening"), (line, self.clock.stderr.read() if self.clock.poll() else "")
        self.start_agents()

    def start_agents(self) -> None:
        net = ["--connect", self.endpoint] + (["--connect", self.connect] if self.connect else [])
        self.procs["leader"] = subprocess.Popen(CLI + ["leader", self.arg, *self.common(), *net],
                                                stderr=subprocess.PIPE)
        for f in self.sc.followers:
            head = [PY, "-c", PROBE] if f.id in self.probe else CLI
            self.procs[f"follower {f.id}"] = subprocess.Popen(
                head + ["follower", self.arg, "--id", str(f.id), "--design", str(self.design), *self.common(), *net],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def clock_line(self, timeout: float) -> str | None:
        sel = selectors.DefaultSelector()
        sel.register(self.clock.stdout, selectors.EVENT_READ)
        try:
            if sel.select(timeout=timeout):
                raw = self.clock.stdout.readline()
                return raw.decode().strip() if raw else None
            return None
        finally:
            sel.close()

    def wait_progress(self, k_min: int) -> int:
        end = time.monotonic() + WAIT
        while time.monotonic() < end:
            line = self.clock_line(end - time.monotonic())
            assert line is not None, "the clock ended early: " + self.clock.stderr.read().decode()
            if line.startswith("progress") and int(line.split()[1]) >= k_min:
                return int(line.split()[1])
        raise AssertionError("no progress")

    def wait(self, timeout: float = WAIT) -> dict[str, int]:
        end = time.monotonic() + timeout
        rcs = {}
        for name, p in self.procs.items():
            try:
                rcs[name] = p.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.cleanup()
                errs = {n: q.stderr.read().decode()[-400:] for n, q in self.procs.items() if q.stderr}
                raise AssertionError(f"{name} of run {self.run_id} did not end: {errs}") from None
        return rcs

    def cleanup(self) -> None:
        if getattr(self, "_clean", False):
            return
        self._clean = True
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        self._clean = True


def launch(tmp: Path, *args: str, run_id: str | None = None, env: dict[str, str] | None = None,
           rerun: tuple[str, ...] = ("--rerun", "off")) -> tuple[subprocess.CompletedProcess, Path, str]:
    run_id = run_id or "L" + uuid.uuid4().hex[:10]
    out = tmp / f"run-{run_id}"
    try:
        cp = subprocess.run(CLI + ["run", *args, "--out", str(out), "--run-id", run_id, *rerun, "--quiet"],
                            capture_output=True, text=True, timeout=120, env=env)
    finally:
        left = wait_gone(run_id, 10)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"
    return cp, out, run_id


# -- exactness -----------------------------------------------------------------------------------


@pytest.mark.parametrize("transport", ["unix", "tcp"])
def test_poscon_run_paper_reproduces_the_simulator(tmp_path, transport):
    sockets = Path(tempfile.mkdtemp(prefix="pt-", dir="/tmp"))  # the launcher's TMPDIR: short paths
    try:
        cp, out, _ = launch(tmp_path, "paper", "--steps", "300", "--transport", transport,
                            env=dict(os.environ, TMPDIR=str(sockets)))
        assert list(sockets.iterdir()) == [], "socket directory left behind"
    finally:
        shutil.rmtree(sockets, ignore_errors=True)
    assert cp.returncode == 0, cp.stderr
    assert "ok, steps 0..300" in cp.stdout and "steps/s" in cp.stdout
    # the run looks failed (negative states): the summary says why, as `poscon simulate` does
    assert "why: the published gains of followers 1, 2, 3, 4 violate the paper's hypotheses" in cp.stdout
    assert "`poscon check paper`" in cp.stdout and "`paper-repaired`" in cp.stdout
    s = summary(out)
    assert s["runtime"]["transport"] == {"unix": "unixsock-stream", "tcp": "tcp"}[transport]
    assert s["status"] == "ok" and s["dropped"]["total"] == {}
    assert s["runtime"]["last_complete_step"] == 300 and s["runtime"]["agents"] == 6
    assert_exact(out, load_scenario("paper"))


@pytest.mark.parametrize("case", ["paper-repaired", "generated-random-state", "generated-router"])
def test_other_scenarios_reproduce_the_simulator(tmp_path, case):
    extra: list[str] = []
    if case == "paper-repaired":
        sc, arg = load_scenario("paper-repaired"), "paper-repaired"
    else:
        sc = generate_scenario(9, seed=3, switching="random", dwell=4,
                               controller="state" if case.endswith("state") else "output")
        path = tmp_path / "gen.toml"
        path.write_text(dumps_scenario(sc))
        sc, arg = load_scenario(path), str(path)
        if case.endswith("router"):
            extra = ["--mode", "router"]
    cp, out, _ = launch(tmp_path, arg, "--steps", "150", "--seed", "5", *extra)
    assert cp.returncode == 0, cp.stderr
    assert "why:" not in cp.stdout  # admissible gains: no hint
    assert summary(out)["status"] == "ok"
    assert len(set(np.load(out / "trajectory.npz")["sigma"].tolist())) > 1, "no switching happened"
    assert_exact(out, sc, seed=5)


def test_a_paced_run_takes_at_least_the_time_its_rate_implies(tmp_path):
    """--rate 40 grants step k no earlier than k / 40 s after step 0: 20 steps take >= 0.5 s."""
    cp, out, _ = launch(tmp_path, "paper", "--steps", "20", "--rate", "40")
    assert cp.returncode == 0, cp.stderr
    rt = summary(out)["runtime"]
    assert rt["rate"] == 40.0 and rt["window"] == 1
    assert rt["run_s"] >= 20 / 40, rt
    assert_exact(out, load_scenario("paper"))


def test_a_run_without_the_gil_state_pin_is_exact(tmp_path):
    """``--pin-threads off`` reaches every child (their command lines, read while they run) and
    the run still equals the simulator."""
    run_id = "P" + uuid.uuid4().hex[:10]
    out = tmp_path / "run"
    p = subprocess.Popen(CLI + ["run", "paper", "--steps", "3000", "--out", str(out), "--run-id", run_id,
                                "--rerun", "off", "--quiet", "--pin-threads", "off"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: dict[str, list[str]] = {}
    try:
        end = time.monotonic() + WAIT
        while p.poll() is None and len(seen) < 7 and time.monotonic() < end:
            for pid in run_processes(run_id):
                try:
                    argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
                except OSError:
                    continue
                if len(argv) > 3 and argv[3] in ("clock", "leader", "follower"):
                    name = argv[3] + (f" {argv[argv.index('--id') + 1]}" if "--id" in argv else "")
                    seen[name] = argv
            time.sleep(0.05)  # polling the OS process table, not synchronizing with the run
        _, err = p.communicate(timeout=120)
    finally:
        kill_run(p, run_id)
    assert p.returncode == 0, err
    assert len(seen) == 7, sorted(seen)
    for name, argv in seen.items():
        i = argv.index("--pin-threads")
        assert argv[i + 1] == "off", (name, argv)
    assert_exact(out, load_scenario("paper"))


def test_a_rerun_save_that_fails_is_an_error_after_the_record(tmp_path):
    """run.rrd cannot be written (a directory is in the way): exit 1 with a message naming the
    save output, and the rest of the run directory written as usual."""
    run_id = "R" + uuid.uuid4().hex[:10]
    (tmp_path / f"run-{run_id}" / "run.rrd").mkdir(parents=True)
    cp, out, _ = launch(tmp_path, "paper", "--steps", "50", run_id=run_id, rerun=("--rerun", "save"))
    assert cp.returncode == 1, cp.stderr
    assert "Rerun output failed: save" in cp.stderr and str(out / "run.rrd") in cp.stderr, cp.stderr
    assert summary(out)["status"] == "ok"
    assert_exact(out, load_scenario("paper"))


# -- what does not belong ------------------------------------------------------------------------


def test_forged_messages_are_dropped_counted_and_never_used(tmp_path):
    """A rogue Zenoh session on the run's mesh sends, at every G2 step, w = 1e3 as follower 4 on
    the key of graph G1 (4 is a neighbour of followers 1 and 5 in G1 only), and garbage of every
    kind. The values equal the simulator's and each follower counts exactly what it was sent.
    Follower 1 also reports from inside its real process: no solver or viewer imported, and its
    memory within the documented targets (PSS, peak RSS); the clock, run with ``--rerun off``,
    never imported rerun."""
    from poscon.shared.transport.options import RuntimeOptions
    from poscon.shared.transport.zenoh_bus import open_bus

    sc = load_scenario("paper")
    T = 500
    run = Procs(tmp_path, sc, "paper", T, probe=frozenset({1, "clock"}))
    try:
        run.start()
        with open_bus(RuntimeOptions(connect=(run.endpoint,), run_id=run.run_id)) as rogue:
            g1 = rogue.publisher(keys.observer(run.run_id, 4, 0))  # to followers 1 and 5
            g2 = rogue.publisher(keys.observer(run.run_id, 4, 1))  # to followers 3 and 5
            sent = {"not_neighbour": 0, "wrong_sender": 0, "foreign_run": 0, "non_finite": 0, "malformed": 0}
            seen: set[int] = set()
            present: set[int] = set()
            rogue.watch(keys.alive_sub(run.run_id),
                        lambda key, alive: alive and present.add(keys.parse_alive(run.run_id, key) or 0))

            def on_grant(payload: bytes) -> None:
                g = codec.decode_grant(payload, run.run_id)
                if not {1, 3, 5} <= present:
                    return
                for j, p in enumerate(g.sigma):
                    s = g.first + j
                    if p != 1 or s in seen or s > T - 150:
                        continue
                    seen.add(s)
                    g1.put(codec.encode(ObserverState(run_id=run.run_id, sender=4, step=s, w=np.full(3, 1e3))))
                    sent["not_neighbour"] += 1
                    if s % 5 == 0:
                        g2.put(codec.encode(ObserverState(run_id=run.run_id, sender=2, step=s, w=np.full(3, 1e3))))
                        g1.put(codec.encode(ObserverState(run_id="intruder", sender=4, step=s, w=np.ones(3))))
                        g1.put(codec.encode(ObserverState(run_id=run.run_id, sender=4, step=s,
                                                          w=np.array([np.inf, 0.0, 0.0]))))
                        g1.put(b"\x96\x01\x01garbage")
                        for k in ("wrong_sender", "foreign_run", "non_finite", "malformed"):
                            sent[k] += 1

            rogue.subscribe(keys.grant(run.run_id), on_grant)
            rcs = run.wait()
        assert all(rc == 0 for rc in rcs.values()), (rcs, run.clock.stderr.read().decode())
        assert sent["not_neighbour"] > 50
        by = summary(run.out)["dropped"]["by_agent"]
        others = {k: v for k, v in sent.items() if k != "wrong_sender" and v}
        assert by["follower 1"] == others
        assert by["follower 5"] == {k: v for k, v in sent.items() if v}
        assert by["follower 3"] == {"wrong_sender": sent["wrong_sender"]}
        assert by["follower 2"] == by["follower 4"] == by["leader"] == by["clock"] == {}
        assert_exact(run.out, sc)
        probe = json.loads(run.procs["follower 1"].stdout.read().decode().strip().splitlines()[-1])
        assert probe["rc"] == 0 and probe["heavy"] == [], probe
        if batch_allowed():  # --sched batch, the default
            assert probe["sched"] == os.SCHED_BATCH, probe
        assert probe["pss_mb"] <= FOLLOWER_PSS_TARGET_MB and probe["anon_mb"] <= FOLLOWER_ANON_TARGET_MB, probe
        assert probe["peak_rss_mb"] <= FOLLOWER_PEAK_RSS_TARGET_MB, probe  # VmHWM (ru_maxrss would count pytest's image)
        clock_probe = json.loads(run.clock.stdout.read().decode().strip().splitlines()[-1])
        assert clock_probe["rc"] == 0 and "rerun" not in clock_probe["heavy"], clock_probe
    finally:
        run.cleanup()
    assert wait_gone(run.run_id, 5) == []


def test_a_foreign_run_on_the_same_mesh_is_ignored(tmp_path):
    """Run B's processes join run A's Zenoh mesh while A runs (each of B's processes also connects
    to A's clock port, so both runs' traffic crosses the same links): different run ids. Both
    complete, exactly, with nothing dropped."""
    sc = load_scenario("paper")
    a = Procs(tmp_path, sc, "paper", 4000)
    b = None
    try:
        a.start()
        b = Procs(tmp_path, sc, "paper", 300, connect=a.endpoint)
        b.start()
        ra, rb = a.wait(), b.wait()
        assert all(rc == 0 for rc in (*ra.values(), *rb.values())), (ra, rb)
        for r in (a, b):
            s = summary(r.out)
            assert s["status"] == "ok" and s["dropped"]["total"] == {}, s["dropped"]
            assert_exact(r.out, sc)
    finally:
        a.cleanup()
        if b is not None:
            b.cleanup()


# -- failures and shutdown -------------------------------------------------------------------------


def test_killing_a_follower_ends_the_run_cleanly_with_its_name(tmp_path):
    sc = load_scenario("paper")
    run = Procs(tmp_path, sc, "paper", 1_000_000, deadline=2.0)
    try:
        run.start()
        run.wait_progress(30)
        run.procs["follower 3"].send_signal(signal.SIGKILL)
        t = time.monotonic()
        rc = run.clock.wait(timeout=run.deadline + 3)
        took = time.monotonic() - t
        err = run.clock.stderr.read().decode()
        assert rc == 1 and "follower 3" in err, err
        assert took <= run.deadline + 1.0, took
        rcs = run.wait(timeout=run.deadline + 3)  # everyone else exits on End
        assert all(rc != 0 for name, rc in rcs.items() if name != "clock"), rcs
        s = summary(run.out)
        assert s["status"] == "aborted" and s["error"]["agent"] == "follower 3", s.get("error")
        K = s["runtime"]["last_complete_step"]
        assert K >= 30
        traj = load_trajectory(run.out)
        assert traj.steps == K and all(np.isfinite(f.x).all() for f in traj.followers.values())
        assert_exact(run.out, sc)  # the partial record is the simulator's first K steps
    finally:
        run.cleanup()
    assert wait_gone(run.run_id, 5) == []


def test_ctrl_c_of_the_launcher_leaves_no_process_behind(tmp_path):
    run_id = "C" + uuid.uuid4().hex[:10]
    out = tmp_path / "run"
    sockets = Path(tempfile.mkdtemp(prefix="pt-", dir="/tmp"))  # the launcher's TMPDIR: short paths
    p = subprocess.Popen(CLI + ["run", "paper", "--steps", "1000000", "--out", str(out), "--run-id", run_id,
                                "--rerun", "off"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=dict(os.environ, TMPDIR=str(sockets)))
    try:
        sel = selectors.DefaultSelector()
        sel.register(p.stderr, selectors.EVENT_READ)
        end = time.monotonic() + WAIT
        while time.monotonic() < end and sel.select(timeout=end - time.monotonic()):
            if p.stderr.readline().startswith(b"step "):
                break
        sel.close()
        assert len(run_processes(run_id)) >= 7, "the run did not start"
        p.send_signal(signal.SIGINT)
        rc = p.wait(timeout=10)
        assert rc == 130
        assert wait_gone(run_id, 3) == []
        assert list(sockets.iterdir()) == [], "socket directory left behind"
        s = summary(out)
        assert s["status"] == "aborted" and s["runtime"]["last_complete_step"] >= 0
        traj = load_trajectory(out)
        assert all(np.isfinite(f.w).all() for f in traj.followers.values())
    finally:
        kill_run(p, run_id)
        p.stdout.close()
        p.stderr.close()
        shutil.rmtree(sockets, ignore_errors=True)


def test_two_runs_side_by_side_do_not_interfere(tmp_path):
    runs = []
    try:
        for i in range(2):
            rid = f"S{i}" + uuid.uuid4().hex[:8]
            out = tmp_path / rid
            runs.append((rid, out, subprocess.Popen(
                CLI + ["run", "paper", "--steps", "1500", "--seed", str(7 + i), "--out", str(out), "--run-id", rid,
                       "--rerun", "off", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
        for rid, out, p in runs:
            _, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
        sc = load_scenario("paper")
        for i, (rid, out, _) in enumerate(runs):
            assert summary(out)["dropped"]["total"] == {}
            assert_exact(out, sc, seed=7 + i)
    finally:
        for rid, _, p in runs:
            kill_run(p, rid)


def batch_allowed() -> bool:
    """Whether this machine lets a thread choose SCHED_BATCH (a sandbox may refuse the call),
    asked of the OS directly in a throwaway thread, so the test process keeps its policy."""
    if not hasattr(os, "SCHED_BATCH"):
        return False
    ok: list[bool] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
            ok.append(True)
        except OSError:
            ok.append(False)

    t = threading.Thread(target=attempt)
    t.start()
    t.join()
    return ok == [True]


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH") or not batch_allowed(), reason="no SCHED_BATCH here")
def test_apply_sched_sets_the_policy_of_the_calling_thread_and_its_children():
    from poscon.shared.transport.process import apply_sched

    seen: dict[str, int] = {}

    def body() -> None:
        assert apply_sched("batch")
        child = threading.Thread(target=lambda: seen.setdefault("child", os.sched_getscheduler(0)))
        child.start()
        child.join()
        seen["self"] = os.sched_getscheduler(0)
        assert apply_sched("normal")
        seen["after"] = os.sched_getscheduler(0)

    t = threading.Thread(target=body)  # a thread of its own: the test process keeps its policy
    t.start()
    t.join()
    assert seen == {"child": os.SCHED_BATCH, "self": os.SCHED_BATCH, "after": os.SCHED_OTHER}
