"""The shared runtime flags: shared/cli/args.py (argparse) and shared/transport/options.py
(RuntimeOptions, validated). Every bad value is an error naming its flag; argv() is the inverse
of the parser (what a launcher passes on to its children)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from poscon.shared.cli.args import add_runtime_args, runtime_options
from poscon.shared.errors import ScenarioError
from poscon.shared.transport.options import CA_CERT, DEFAULT_DEADLINE, RuntimeOptions, identity_files


def parse(argv: list[str]) -> RuntimeOptions:
    p = argparse.ArgumentParser(prog="t")
    add_runtime_args(p)
    return runtime_options(p.parse_args(argv))


def test_flag_defaults_are_the_programs_defaults():
    assert parse([]) == RuntimeOptions(pin_threads=True)  # the programs pin; a library user does not
    assert RuntimeOptions().pin_threads is False
    assert RuntimeOptions().deadline == DEFAULT_DEADLINE and RuntimeOptions().sched == "batch"
    with pytest.raises(AttributeError):
        RuntimeOptions().mode = "client"  # type: ignore[misc]  -- frozen: validated once


@pytest.mark.parametrize("opts", [
    RuntimeOptions(),
    RuntimeOptions(pin_threads=True, sched="normal"),
    RuntimeOptions(connect=("tcp/127.0.0.1:7447", "unixsock-stream//tmp/p/clock.sock"), listen=("tcp/127.0.0.1:0",),
                   mode="client", run_id="r-1_x", deadline=0.25,
                   zenoh_set=(("transport/link/tx/lease", "2000"), ("metadata", "{name: 'a=b'}"))),
], ids=["defaults", "knobs", "everything"])
def test_argv_is_the_inverse_of_the_parser(opts, tmp_path):
    assert parse(opts.argv()) == opts
    conf = tmp_path / "z.json5"
    conf.write_text("{}", encoding="utf-8")
    with_file = RuntimeOptions(config=conf, zenoh_set=opts.zenoh_set)
    assert parse(with_file.argv()) == with_file


@pytest.fixture
def secure_dir(tmp_path):
    """A --secure directory as far as the options look: a directory with a CA certificate
    (the certificates themselves: tests/test_certs.py, tests/test_secure_transport.py)."""
    d = tmp_path / "certs"
    d.mkdir()
    (d / CA_CERT).write_text("-----BEGIN CERTIFICATE-----\n", encoding="utf-8")
    return d


def test_secure_round_trips_and_needs_tls_endpoints(secure_dir):
    opts = RuntimeOptions(secure=secure_dir, listen=("tls/127.0.0.1:0",), connect=("tls/10.0.0.5:7447",), run_id="r")
    assert parse(opts.argv()) == opts and opts.argv()[-2:] == ["--secure", str(secure_dir)]
    assert parse(["--secure", str(secure_dir)]).secure == secure_dir
    assert parse([]).secure is None and "--secure" not in RuntimeOptions().argv()
    for flag, ep in (("--listen", "tcp/127.0.0.1:0"), ("--connect", "unixsock-stream//tmp/x.sock"),
                     ("--connect", "quic/127.0.0.1:7447")):
        with pytest.raises(ScenarioError) as e:
            parse(["--secure", str(secure_dir), flag, ep])
        assert e.value.where == flag and "tls/HOST:PORT" in str(e.value) and ep in str(e.value)
    assert parse(["--listen", "tcp/127.0.0.1:0"]).secure is None  # plain endpoints stay fine without it


def test_secure_needs_a_directory_with_the_ca(tmp_path, secure_dir):
    for d, why in ((tmp_path / "nope", "no such directory"), (tmp_path, f"holds no CA certificate {CA_CERT}")):
        with pytest.raises(ScenarioError) as e:
            parse(["--secure", str(d)])
        assert e.value.where == f"--secure {d}" and why in str(e.value) and "poscon certs init" in str(e.value)
    assert identity_files(secure_dir, "follower-3") == (secure_dir / "follower-3.crt", secure_dir / "follower-3.key")


def test_zenoh_set_keeps_order_and_splits_at_the_first_equals_sign():
    opts = parse(["--zenoh-set", "metadata={name: 'x=y'}", "--zenoh-set", " transport/link/tx/lease = 1500 "])
    assert opts.zenoh_set == (("metadata", "{name: 'x=y'}"), ("transport/link/tx/lease", "1500"))


BAD_VALUES = {  # flag -> values it must refuse
    "--run-id": ["a/b", "", "x" * 65, "r*"],
    "--deadline": ["0", "-1", "nan", "inf", "3600.5"],
    "--connect": ["127.0.0.1:7447", "smoke/x"],
    "--listen": ["tcp/ 127.0.0.1:1", ""],
    "--zenoh-set": ["transport/link/tx/lease", "=1", "no/such/path=1", "transport/link/tx/lease=soon",
                    "transport/link/tx/lease='2000'", "mode=peer",  # a JSON5 string needs its quotes
                    "transport/link/tx/lease="],
}
BAD_FLAGS = [([flag, v], flag) for flag, values in BAD_VALUES.items() for v in values]
BAD_FLAGS.append((["--connect", "tcp/127.0.0.1:1", "--connect", "smoke/x"], "--connect"))  # any of several


@pytest.mark.parametrize("argv,flag", BAD_FLAGS, ids=[" ".join(a) for a, _ in BAD_FLAGS])
def test_every_bad_value_is_an_error_naming_its_flag(argv, flag):
    with pytest.raises(ScenarioError) as e:
        parse(argv)
    assert e.value.where == flag
    assert str(e.value).startswith(f"{flag}: ")


def test_a_missing_config_file_names_the_flag_and_the_file(tmp_path):
    missing = tmp_path / "nope.json5"
    with pytest.raises(ScenarioError) as e:
        parse(["--config", str(missing)])
    assert e.value.where == f"--config {missing}" and "no such Zenoh config file" in str(e.value)


@pytest.mark.parametrize("field,value,flag", [("mode", "bridge", "--mode"), ("sched", "fifo", "--sched"),
                                              ("deadline", 0.0, "--deadline"), ("run_id", "a b", "--run-id"),
                                              ("listen", ("tcp/x", "x"), "--listen"),
                                              ("zenoh_set", (("nope", "1"),), "--zenoh-set")])
def test_options_built_in_code_are_validated_the_same(field, value, flag):
    with pytest.raises(ScenarioError) as e:
        RuntimeOptions(**{field: value})
    assert e.value.where == flag


@pytest.mark.parametrize("argv,flag", [(["--mode", "bridge"], "--mode"), (["--sched", "fifo"], "--sched"),
                                       (["--pin-threads", "yes"], "--pin-threads"),
                                       (["--deadline", "soon"], "--deadline")])
def test_argparse_rejects_what_it_can_check_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit) as e:
        parse(argv)
    assert e.value.code == 2
    assert f"argument {flag}" in capsys.readouterr().err


def loaded_after(code: str, *argv: str) -> set[str]:
    """The modules a fresh interpreter holds after running ``code``."""
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport json, sys; print(json.dumps(sorted(sys.modules)))",
                          *argv], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout))


def test_the_flags_load_zenoh_only_to_check_a_zenoh_set(secure_dir):
    """--help and option parsing stay light: zenoh is imported only to check --zenoh-set pairs."""
    code = ("import argparse, sys\nfrom poscon.shared.cli.args import add_runtime_args, runtime_options\n"
            "p = argparse.ArgumentParser(); add_runtime_args(p); runtime_options(p.parse_args(sys.argv[1:]))")
    assert "zenoh" not in loaded_after(code, "--connect", "tcp/127.0.0.1:7447", "--run-id", "r", "--pin-threads", "off")
    assert not {m for m in loaded_after(code, "--secure", str(secure_dir), "--listen", "tls/127.0.0.1:0")
                if m.startswith(("zenoh", "cryptography"))}
    assert "zenoh" in loaded_after(code, "--zenoh-set", "transport/link/tx/lease=2000")


def test_the_options_record_needs_no_argparse_and_no_cli():
    """shared.cli builds on shared.transport, never the reverse."""
    loaded = loaded_after("import poscon.shared.transport.options")
    assert not {m for m in loaded if m == "argparse" or m.startswith(("poscon.shared.cli", "zenoh"))}
