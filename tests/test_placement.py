"""Placement files (``poscon launch``): every bad case is exit 2 from the CLI, naming the file,
the host and the field, with nothing started and nothing written; a good file's ``--check``
starts nothing either. No namespaces needed: the hosts here are this machine, or prefixes that
fail on purpose.
"""

from __future__ import annotations

import os
import signal
import socket
import textwrap
from pathlib import Path

import pytest

from poscon.coordinator.cli import main as cli
from poscon.coordinator.launch.placement import assign, parse_placement
from poscon.shared.errors import ScenarioError
from poscon.shared.model.load import load_scenario
from tests.test_runtime import assert_exact, run_processes, summary, wait_gone

RUN_ID = "placement-test"

GOOD = """
scenario = "paper"
steps = 10
out = "out"
run_id = "placement-test"
[topology]
port = {port}
[hosts.here]
address = "127.0.0.1"
[hosts.also]
run = "env"
address = "127.0.0.1"
[agents]
clock = "here"
leader = "here"
followers = {{ also = [2] }}
spread = ["here", "also"]
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def good(**replace: str) -> str:
    text = GOOD.format(port=free_port())
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


def launch(tmp_path: Path, text: str, capsys, *flags: str) -> tuple[int, str, str]:
    path = tmp_path / "placement.toml"
    path.write_text(textwrap.dedent(text))
    rc = cli(["launch", str(path), "--rerun", "off", *flags])
    cap = capsys.readouterr()
    assert not (tmp_path / "out").exists(), "a run directory was written"
    assert run_processes(RUN_ID) == [], "a process was started"
    return rc, cap.out, cap.err


def refused(tmp_path: Path, text: str, capsys, *expected: str) -> str:
    rc, _, err = launch(tmp_path, text, capsys)
    assert rc == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for piece in (str(tmp_path / "placement.toml"), *expected):
        assert piece in err, (piece, err)
    return err


# -- agents ------------------------------------------------------------------------------------


def test_an_unknown_agent_is_named(tmp_path, capsys):
    refused(tmp_path, good(**{"also = [2]": "also = [2, 9]"}), capsys,
            "agents: followers.also", "unknown agent", "no follower 9")


def test_an_agent_placed_twice_is_named_with_both_hosts(tmp_path, capsys):
    refused(tmp_path, good(**{"also = [2]": "also = [2], here = [2]"}), capsys,
            "agents: followers.here", "follower 2 is placed twice", "'also'")


def test_an_agent_placed_nowhere_is_named(tmp_path, capsys):
    refused(tmp_path, good(**{'spread = ["here", "also"]\n': ""}), capsys,
            "agents", "followers [1, 3, 4, 5] are placed nowhere")


def test_a_clock_or_leader_placed_nowhere_is_named(tmp_path, capsys):
    refused(tmp_path, good(**{'leader = "here"\n': ""}), capsys, "agents: leader", "required: the host that runs it")


@pytest.mark.parametrize("field, change", [
    ("agents: clock", {'clock = "here"': 'clock = "lab9"'}),
    ("agents: spread", {'spread = ["here", "also"]': 'spread = ["here", "lab9"]'}),
    ("agents: followers.lab9", {"also = [2]": "lab9 = [2]"}),
    ("topology: router_host", {"[topology]": '[topology]\nmode = "router"\nrouter = "process"\nrouter_host = "lab9"'}),
])
def test_an_unknown_host_is_named_with_its_field(tmp_path, capsys, field, change):
    refused(tmp_path, good(**change), capsys, field, "unknown host 'lab9'", "hosts: here, also")


# -- hosts -------------------------------------------------------------------------------------


@pytest.mark.parametrize("address", ["10.0.0.300", "not an address", "1.2.3", ""])
def test_a_bad_address_is_named(tmp_path, capsys, address):
    refused(tmp_path, good(**{'[hosts.also]\nrun = "env"\naddress = "127.0.0.1"':
                              f'[hosts.also]\nrun = "env"\naddress = "{address}"'}), capsys,
            "hosts.also: address")


@pytest.mark.parametrize("prefix", ["false", "/nonexistent/poscon-prefix", "sh -c 'exit 7' --"])
def test_a_host_whose_command_prefix_fails_is_named_before_anything_starts(tmp_path, capsys, prefix):
    err = refused(tmp_path, good(**{'run = "env"': f'run = "{prefix}"'}), capsys,
                  "hosts.also: run", "true` failed")
    assert "exit" in err


def test_a_remote_prefix_that_fails_is_named(tmp_path, capsys):
    refused(tmp_path, good(**{'run = "env"': 'run = ["sh", "-c", "exit 5"]\nremote = true'}), capsys,
            "hosts.also: run", "exit 5")


def test_an_address_that_is_not_this_hosts_is_named(tmp_path, capsys):
    # 192.0.2.0/24 is reserved for documentation: no interface of this machine has it
    refused(tmp_path, good(**{'[hosts.here]\naddress = "127.0.0.1"': '[hosts.here]\naddress = "192.0.2.7"'}),
            capsys, "hosts.here: address", "cannot listen on 192.0.2.7", "this host's address")


def test_an_address_that_is_not_the_prefixed_hosts_is_named(tmp_path, capsys):
    # the same check through the prefix, with the host's own interpreter
    refused(tmp_path, good(**{'[hosts.also]\nrun = "env"\naddress = "127.0.0.1"':
                              '[hosts.also]\nrun = "env"\naddress = "192.0.2.8"'}),
            capsys, "hosts.also: address", "cannot listen on 192.0.2.8")


def test_the_clocks_port_in_use_is_named(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        text = good().replace("[topology]\nport = ", f"[topology]\nport = {port}\n# ")
        refused(tmp_path, text, capsys, "hosts.here: address", f"127.0.0.1 port {port}", "port free")


def test_an_agents_port_in_use_is_named_with_its_agent(tmp_path, capsys):
    """Mesh agents listen on peer_port + id: follower 2 (on host also, probed through its prefix)
    would take a port some other process holds."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        clock = free_port()
        while port - 2 <= clock <= port + 3:  # the clock's port must lie outside the agents' range
            clock = free_port()
        text = GOOD.format(port=clock).replace("[topology]\n", f"[topology]\npeer_port = {port - 2}\n")
        refused(tmp_path, text, capsys, "hosts.also: address", f"127.0.0.1 port {port} (for follower 2)")


def test_a_python_without_poscon_is_named(tmp_path, capsys):
    refused(tmp_path, good(**{'run = "env"': 'run = "env"\npython = "/nonexistent/python3"'}), capsys,
            "hosts.also: python")


# -- fields ------------------------------------------------------------------------------------


@pytest.mark.parametrize("change, expected", [
    ({'steps = 10': 'steps = 10\ncolour = "red"'}, ("unknown field 'colour'",)),
    ({'address = "127.0.0.1"\n[hosts.also]': 'address = "127.0.0.1"\nport = 1\n[hosts.also]'},
     ("hosts.here", "unknown field 'port'")),
    ({"[topology]": '[topology]\nmode = "star"'}, ("topology: mode", "'star'")),
    ({"[topology]": '[topology]\nrouter = "clock"'}, ("topology", "apply to mode = \"router\" only")),
    ({"[topology]\nport = ": "[topology]\nport = -1\n# "}, ("topology: port", "0..65535")),
    ({"[topology]\nport = ": "[topology]\nport = 65536\n# "}, ("topology: port", "0..65535")),
    ({"[topology]\nport = ": "[topology]\nport = 65535\n# "}, ("topology: peer_port", "port + 1 = 65536")),
    ({"[topology]\nport = ": "[topology]\npeer_port = -1\nport = "}, ("topology: peer_port", "0..65535")),
    ({"[topology]": '[topology]\nmode = "router"\npeer_port = 9000'}, ("topology: peer_port", "mesh\" only")),
    ({"[topology]\nport = ": "[topology]\npeer_port = 65533\nport = "}, ("topology: peer_port", "65533..65538",
                                                                        "past 65535")),
    ({"[topology]\nport = ": "[topology]\nport = 40000\npeer_port = 39998\n# "},
     ("topology: peer_port", "39998..40003", "the clock's port 40000")),
    ({"steps = 10": "steps = 0"}, ("steps: --steps", ">= 1")),
    ({"steps = 10": 'steps = "ten"'}, ("steps", "must be int")),
    ({"[topology]": "[run]\ndeadline = -1.0\n[topology]"}, ("run: deadline", "(0, 3600]")),
    ({"[topology]": '[run]\nwindow = "wide"\n[topology]'}, ("run: window", "must be int")),
    ({"[topology]": "[run]\nwindow = 0\n[topology]"}, ("run: window", "1..")),
    ({"[topology]": "[run]\nlease = 2\n[topology]"}, ("run", "unknown field 'lease'")),
    ({"[topology]": '[run]\nzenoh_set = ["nonsense"]\n[topology]'}, ("run: zenoh_set", "PATH=VALUE")),
    ({'scenario = "paper"': 'scenario = "no-such-scenario"'}, ("scenario: no-such-scenario", "no such scenario")),
    ({'scenario = "paper"': ''}, ("scenario", "required")),
    ({'run = "env"': "run = 5"}, ("hosts.also: run", "command string")),
    ({"[agents]": "[agents]\ncolour = 1"}, ("agents", "unknown field 'colour'")),
])
def test_a_bad_field_is_named(tmp_path, capsys, change, expected):
    refused(tmp_path, good(**change), capsys, *expected)


def test_not_toml_is_refused(tmp_path, capsys):
    refused(tmp_path, "scenario = [", capsys, "not valid TOML")


def test_a_missing_file_is_refused(tmp_path, capsys):
    assert cli(["launch", str(tmp_path / "nope.toml")]) == 2
    assert "cannot read the placement file" in capsys.readouterr().err


# -- good files --------------------------------------------------------------------------------


def test_check_of_a_good_file_prints_the_placement_and_starts_nothing(tmp_path, capsys):
    text = good()
    port = int(text.split("port = ")[1].split()[0])
    rc, out, err = launch(tmp_path, text, capsys, "--check")
    assert rc == 0, err
    lines = out.splitlines()
    assert "paper, 5 followers, 10 steps, mesh" in lines[0] and "run placement-test" in lines[0]
    assert f"port {port}, agents on ports {port + 1}..{port + 6}," in lines[0]
    # follower 2 explicitly on also; 1, 3, 4, 5 round-robin over here, also
    assert lines[1].split()[:2] == ["here", "127.0.0.1"] and lines[1].endswith(": clock, leader, 1, 4")
    assert lines[2].split()[:3] == ["also", "127.0.0.1", "env:"] and lines[2].endswith(": 2, 3, 5")


def test_round_robin_goes_over_the_spread_hosts_in_id_order_after_the_explicit_ones():
    pl = parse_placement(good().replace('followers = { also = [2] }', 'followers = { here = [4] }'),
                         "p.toml", Path("."))
    assert assign(pl, [1, 2, 3, 4, 5]) == {"clock": "here", "leader": "here", "follower 4": "here",
                                           "follower 1": "here", "follower 2": "also", "follower 3": "here",
                                           "follower 5": "also"}
    pl = parse_placement(good().replace("[topology]", '[topology]\nmode = "router"\nrouter = "process"\n'
                                        'router_host = "also"'), "p.toml", Path("."))
    assert assign(pl, [1, 2, 3, 4, 5])["router"] == "also"


def test_paths_are_relative_to_the_placement_file_and_ssh_is_remote():
    pl = parse_placement(good().replace('scenario = "paper"', 'scenario = "sc/my.toml"\ndesign = "d.json"')
                         .replace('run = "env"', 'run = "ssh -p 2222 alice@lab2"'), "p.toml", Path("/base"))
    assert pl.scenario == "/base/sc/my.toml" and pl.design == Path("/base/d.json") and pl.out == Path("/base/out")
    assert pl.hosts["also"].run == ("ssh", "-p", "2222", "alice@lab2") and pl.hosts["also"].remote
    assert not pl.hosts["here"].remote and pl.hosts["here"].run == ()
    assert pl.hosts["here"].endpoint(7447) == "tcp/127.0.0.1:7447"


def test_a_mesh_agent_listens_on_its_port_and_dials_each_partner_of_lower_id_once(tmp_path):
    """The network flags ``poscon launch`` gives each agent of a mesh: it listens on its host's
    address at peer_port + id and connects to the clock and to the agents of lower id it
    exchanges states with (``graphs.link_partners``): every pair of partners linked by exactly
    one dialler, so that Zenoh redials the link after a cut."""
    from poscon.coordinator.launch.launch import PlacedLaunch, plan_placement
    from poscon.shared.model.graphs import neighbours

    pl = parse_placement(good().replace("port = ", "peer_port = 9100\nport = ", 1), "p.toml", tmp_path)
    plan, where = plan_placement(pl, out=tmp_path / "out", run_id="r", rerun_argv=(), quiet=True)
    launch = PlacedLaunch(plan, pl, where, {})
    launch.endpoint = "tcp/127.0.0.1:7447"
    sc = plan.sc
    names = {0: "leader", **{i: f"follower {i}" for i in sc.ids}}
    dialled = set()
    for a, name in names.items():
        argv = launch._net(name)
        listen = [argv[k + 1] for k, w in enumerate(argv) if w == "--listen"]
        connect = [argv[k + 1] for k, w in enumerate(argv) if w == "--connect"]
        assert listen == [f"tcp/127.0.0.1:{9100 + a}"], (name, argv)
        assert connect[0] == "tcp/127.0.0.1:7447", (name, argv)
        for ep in connect[1:]:
            b = int(ep.rsplit(":", 1)[1]) - 9100
            assert b < a and (b, a) not in dialled, (name, ep)
            dialled.add((b, a))
    talk = {tuple(sorted((j, i))) for g in sc.graphs for i in sc.ids for j in neighbours(g, i)}
    assert dialled == talk
    assert launch._net("follower3-1") == launch._net("follower 3")  # a restart: the same port and dials


def test_an_ipv6_address_gets_brackets_in_its_endpoint():
    pl = parse_placement(good().replace('address = "127.0.0.1"\n[hosts.also]', 'address = "::1"\n[hosts.also]'),
                         "p.toml", Path("."))
    assert pl.hosts["here"].endpoint(7447) == "tcp/[::1]:7447"


def test_the_parser_raises_scenario_errors_only():
    with pytest.raises(ScenarioError, match="p.toml: hosts"):
        parse_placement('scenario = "paper"\n[agents]\nclock = "a"', "p.toml", Path("."))


# -- a run on this machine -----------------------------------------------------------------------


@pytest.mark.parametrize("topology", ['mode = "mesh"', 'mode = "router"\nrouter = "process"\nrouter_host = "also"'])
def test_port_zero_runs_on_the_port_the_clock_or_the_router_bound(tmp_path, capsys, topology):
    """Port 0: the clock (mesh) or the router process listens on a free port and reports it; the
    launcher connects everyone there. The run equals the simulator's."""
    path = tmp_path / "placement.toml"
    path.write_text(textwrap.dedent(good(**{"[topology]\nport = ": f"[topology]\n{topology}\nport = 0\n# "})))
    try:
        rc = cli(["launch", str(path), "--rerun", "off"])
    finally:
        left = wait_gone(RUN_ID, 10)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert left == [], f"processes left behind: {left}"
    assert "port 0," in cap.out.splitlines()[0]
    out = tmp_path / "out"
    assert summary(out)["status"] == "ok" and summary(out)["runtime"]["last_complete_step"] == 10
    assert_exact(out, load_scenario("paper"))
