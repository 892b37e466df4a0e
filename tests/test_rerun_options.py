"""coordinator/viz/options.py: the --rerun flags, RerunOptions, and what importing the viewer costs."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from poscon.coordinator.viz import options
from poscon.coordinator.viz.options import RerunOptions, add_rerun_args, options_from_args, rerun_argv
from poscon.shared.errors import ScenarioError

VIZ_MODULES = ["poscon.coordinator.viz.options", "poscon.coordinator.viz.sink", "poscon.coordinator.viz.channel",
               "poscon.coordinator.viz.encoding", "poscon.coordinator.viz.report", "poscon.coordinator.viz.blueprint",
               "poscon.coordinator.viz.replay", "poscon.coordinator.viz.figures"]


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    p.add_argument("scenario", nargs="?")
    add_rerun_args(p)
    return p.parse_args(argv)


def test_options_from_flags(tmp_path):
    o = options_from_args(parse(["paper"]), tmp_path)
    assert o.modes == ("save",) and o.save_path == tmp_path / "run.rrd" and o.enabled
    o = options_from_args(parse(["paper", "--rerun", "connect", "rerun+http://127.0.0.1:5/proxy",
                                 "--rerun", "save"]), tmp_path)
    assert o.modes == ("connect", "save") and o.url == "rerun+http://127.0.0.1:5/proxy"
    o = options_from_args(parse(["--rerun", "connect"]), None)
    assert o.modes == ("connect",) and o.url == "rerun+http://127.0.0.1:9876/proxy" and o.save_path is None
    o = options_from_args(parse(["--rerun-url", "rerun+http://h:1/proxy"]), tmp_path)
    assert o.modes == ("save", "connect") and o.url == "rerun+http://h:1/proxy"
    assert not options_from_args(parse(["--rerun", "off"]), tmp_path).enabled
    with pytest.raises(ScenarioError, match="off"):
        options_from_args(parse(["--rerun", "off", "--rerun", "save"]), tmp_path)
    with pytest.raises(ScenarioError, match="run directory"):
        options_from_args(parse(["--rerun", "save"]), None)
    with pytest.raises(ScenarioError, match="two different URLs"):
        options_from_args(parse(["--rerun", "connect", "rerun+http://a:1/proxy", "--rerun-url", "rerun+http://b:1/proxy"]),
                          None)
    with pytest.raises(SystemExit):
        parse(["--rerun", "connect", "paper"])  # a positional swallowed: a clear usage error
    with pytest.raises(SystemExit):
        parse(["--rerun", "bogus"])
    with pytest.raises(ScenarioError, match="rerun-url"):
        RerunOptions(modes=("connect",), url="http://x:1/")
    with pytest.raises(ScenarioError, match="twice"):
        RerunOptions(modes=("save", "save"), save_path=tmp_path / "a.rrd")
    with pytest.raises(ScenarioError, match="must differ"):
        RerunOptions(modes=("serve-web",), grpc_port=9000, web_port=9000)
    with pytest.raises(ScenarioError, match="port number"):
        RerunOptions(modes=("spawn",), spawn_port=70000)
    with pytest.raises(TypeError):
        RerunOptions(("save",))  # keyword-only


def test_the_defaults_are_rerun_s_own_and_defined_once(tmp_path):
    """A plain `rerun` viewer listens on 9876, its web viewer on 9090: flags, options and URLs
    all take them from options.py."""
    assert (options.DEFAULT_GRPC_PORT, options.DEFAULT_WEB_PORT) == (9876, 9090)
    assert options.DEFAULT_URL == "rerun+http://127.0.0.1:9876/proxy"
    o = options_from_args(parse([]), tmp_path)
    assert (o.spawn_port, o.grpc_port, o.web_port, o.url) == (9876, 9876, 9090, options.DEFAULT_URL)
    assert RerunOptions(save_path=tmp_path / "a.rrd") == RerunOptions(
        save_path=tmp_path / "a.rrd", spawn_port=9876, grpc_port=9876, web_port=9090, url=options.DEFAULT_URL)
    assert options.url_address("rerun+http://h:5/proxy") == ("h", 5)
    assert options.url_address("rerun+http://[::1]:7/proxy") == ("::1", 7)
    assert options.url_address("rerun://h/proxy") == ("h", 9876)


@pytest.mark.parametrize("argv", [[], ["--rerun", "off"], ["--rerun", "connect", "rerun+http://h:1/proxy", "--rerun", "save"],
                                  ["--rerun", "serve-web", "--rerun-web-port", "8000", "--rerun-grpc-port", "8001"],
                                  ["--rerun-url", "rerun+http://h:2/proxy"]])
def test_flags_pass_on_unchanged(argv, tmp_path):
    """A launcher forwards rerun_argv(args) to the clock: the clock ends up with the same options."""
    a = parse(["paper", *argv])
    b = parse(["paper", *rerun_argv(a)])
    assert options_from_args(a, tmp_path) == options_from_args(b, tmp_path)


def test_off_and_module_import_load_no_rerun():
    """Importing every viewer module, and a whole `--rerun off` sink's life, import no rerun."""
    code = (
        "import importlib, sys, argparse\n"
        "import numpy as np\n"
        f"for m in {VIZ_MODULES!r}: importlib.import_module(m)\n"
        "from poscon.coordinator.viz.options import add_rerun_args, options_from_args\n"
        "from poscon.coordinator.viz.sink import RerunSink\n"
        "from poscon.shared.model.load import load_scenario\n"
        "p = argparse.ArgumentParser(); add_rerun_args(p)\n"
        "o = options_from_args(p.parse_args(['--rerun', 'off']), None)\n"
        "s = RerunSink(o, load_scenario('paper'), None, {})\n"
        "s.log_block(0, [0], np.zeros((1, 3)), {}); s.mark_link(0, 1, 2, 'dropped'); s.close()\n"
        "assert s.failures() == [] and s.stats()['channels'] == {}\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('rerun', 'rerun_bindings', 'pyarrow')], 'rerun imported'\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
