"""Integrity without --secure, with real processes: the roll call refuses an agent of another
experiment (its Ready's digest), and a well-formed forged state on a real key is detected, not
silently used (the run fails naming it). Only ``--secure`` prevents impersonation
(``deploy/SECURITY.md``); these checks make the remaining attacks and mistakes loud."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from poscon.shared.model.gains import write_design
from poscon.shared.model.graphs import out_neighbours
from poscon.shared.model.load import load_scenario
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import ObserverState
from tests.test_protocol import hand_design
from tests.test_runtime import CLI, Procs, wait_gone

pytestmark = pytest.mark.slow


class OtherDesign(Procs):
    """Follower ``odd`` reads another design.json than everyone else."""

    odd = 2

    def start_agents(self) -> None:
        other = self.tmp / f"other-{self.run_id}.json"
        write_design(hand_design(self.sc, 0.27), other)
        net = ["--connect", self.endpoint]
        self.procs["leader"] = subprocess.Popen(CLI + ["leader", self.arg, *self.common(), *net], stderr=subprocess.PIPE)
        for f in self.sc.followers:
            design = other if f.id == self.odd else self.design
            self.procs[f"follower {f.id}"] = subprocess.Popen(
                CLI + ["follower", self.arg, "--id", str(f.id), "--design", str(design), *self.common(), *net],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_a_follower_started_with_another_design_is_refused_naming_it(tmp_path):
    sc = load_scenario("paper")
    run = OtherDesign(tmp_path, sc, "paper", 200)
    try:
        run.start()
        rc = run.clock.wait(timeout=60)  # an agent that never reached the clock is left to cleanup
        err = run.clock.stderr.read().decode()
    finally:
        run.cleanup()
    assert rc == 1, err
    assert "follower 2 refused at the roll call: its gains or mu (design.json) differs from the clock's" in err, err
    assert "Traceback" not in err
    s = json.loads((run.out / "summary.json").read_text())
    assert s["status"] == "aborted" and s["error"]["agent"] == "follower 2" and s["runtime"]["last_complete_step"] == -1
    assert wait_gone(run.run_id, 5) == []


def test_a_forged_well_formed_state_on_a_real_key_fails_the_run_naming_it(tmp_path):
    """A rogue session publishes, ahead of follower 2, well-formed states of follower 2 (w = 1e3)
    on its real keys for steps the run is about to take. Its neighbours see two different states
    of one sender and step: they fail naming the forgery, and the run ends aborted, not "ok"."""
    from poscon.shared.transport.options import RuntimeOptions
    from poscon.shared.transport.zenoh_bus import open_bus

    sc = load_scenario("paper")
    run = Procs(tmp_path, sc, "paper", 3000, window=4)
    try:
        run.start()
        with open_bus(RuntimeOptions(connect=(run.endpoint,), run_id=run.run_id)) as rogue:
            pubs = {p: rogue.publisher(keys.observer(run.run_id, 2, p)) for p, g in enumerate(sc.graphs)
                    if out_neighbours(g, 2)}
            sent: set[int] = set()

            def on_grant(payload: bytes) -> None:
                g = codec.decode_grant(payload, run.run_id)
                for j, p in enumerate(g.sigma):
                    s = g.first + j + 2  # steps just ahead of the grant: before follower 2 gets there
                    if s not in sent and p in pubs and s > 20:
                        sent.add(s)
                        pubs[p].put(codec.encode(ObserverState(run_id=run.run_id, sender=2, step=s,
                                                               w=np.full(sc.leader.n, 1e3))))

            rogue.subscribe(keys.grant(run.run_id), on_grant)
            rcs = run.wait()
        errs = {n: (p.stderr.read().decode() if p.stderr else "") for n, p in run.procs.items()}
    finally:
        run.cleanup()
    assert sent, "the rogue sent nothing"
    assert rcs["clock"] == 1, errs["clock"]
    flagged = [n for n, e in errs.items() if "two different states of follower 2" in e]
    assert flagged, errs
    s = json.loads((run.out / "summary.json").read_text())
    assert s["status"] == "aborted" and s["runtime"]["last_complete_step"] < 3000
    assert wait_gone(run.run_id, 5) == []
