"""coordinator/security/certs.py and ``poscon certs``: real certificates made with the
cryptography package, read back and checked with it; expiry tested by issuing certificates
"in the past" (``now=``), never by waiting."""

from __future__ import annotations

import datetime as dt
import ipaddress
import shutil
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from poscon.coordinator.cli import main as poscon_main
from poscon.coordinator.commands import certs as certs_cmd
from poscon.coordinator.security import certs
from poscon.shared.errors import ScenarioError
from poscon.shared.model.load import load_scenario
from poscon.shared.transport.acl import process_names
from poscon.shared.transport.options import CA_CERT, identity_files
from tests.test_options import loaded_after

PAST = dt.datetime(2020, 1, 1, tzinfo=dt.timezone.utc)


@pytest.fixture(scope="module")
def names() -> tuple[str, ...]:
    return process_names(load_scenario("paper"))


@pytest.fixture
def made(tmp_path, names) -> Path:
    d = tmp_path / "certs"
    certs.init(d, names, hosts=("10.0.0.5", "node-a.lan"))
    return d


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def contents(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_init_writes_a_ca_and_one_private_pair_per_process(made, names):
    assert mode(made) == 0o700
    assert sorted(p.name for p in made.iterdir()) == sorted(
        ["ca.crt", "ca.key", *(f"{n}.{ext}" for n in names for ext in ("crt", "key"))])
    assert mode(made / "ca.key") == 0o600
    ca = x509.load_pem_x509_certificate((made / CA_CERT).read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    for n in names:
        crt, key = identity_files(made, n)
        assert mode(key) == 0o600 and mode(crt) == 0o644
        cert = x509.load_pem_x509_certificate(crt.read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == n
        cert.verify_directly_issued_by(ca)  # raises if not signed by this CA
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1"),
                                                           ipaddress.ip_address("10.0.0.5")]
        assert san.get_values_for_type(x509.DNSName) == ["node-a.lan"]
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}  # listens and connects
        assert cert.not_valid_after_utc - cert.not_valid_before_utc == dt.timedelta(days=certs.LEAF_DAYS, minutes=1)
        certs.check_identity(made, n)
    rows = certs.show(made)
    assert [r.name for r in rows] == ["CA", *names]
    assert all(r.status == certs.OK for r in rows)
    assert len({r.fingerprint for r in rows}) == len(rows) and all(len(r.fingerprint) == 64 for r in rows)


def test_two_inits_make_two_cas_whose_certificates_are_foreign_to_each_other(tmp_path, made):
    other = tmp_path / "other"
    certs.init(other, ["follower-3"])
    for ext in ("crt", "key"):
        shutil.copy(other / f"follower-3.{ext}", made / f"follower-3.{ext}")
    (made / "follower-3.key").chmod(0o600)
    assert {r.name: r.status for r in certs.show(made)}["follower-3"] == certs.FOREIGN_CA
    with pytest.raises(ScenarioError) as e:
        certs.check_identity(made, "follower-3")
    assert e.value.where == str(made / "follower-3.crt") and "foreign CA" in str(e.value)
    certs.check_identity(made, "follower-2")  # the others still fine


def test_an_expired_certificate_is_reported_and_refused_and_renew_replaces_it(tmp_path, names):
    d = tmp_path / "old"
    certs.init(d, names, days=1, now=PAST)  # issued in 2020 for one day: expired now, its CA is not
    rows = {r.name: r for r in certs.show(d)}
    assert rows["CA"].status == certs.OK
    assert all(rows[n].status == certs.EXPIRED for n in names)
    assert rows["leader"].not_after == PAST + dt.timedelta(days=1)
    assert {r.name: r.status for r in certs.show(d, now=PAST)}["leader"] == certs.OK  # it was valid then
    with pytest.raises(ScenarioError) as e:
        certs.check_identity(d, "leader")
    assert e.value.where == str(d / "leader.crt") and "expired" in str(e.value) and "--renew" in str(e.value)
    with pytest.raises(ScenarioError) as e:
        certs.add(d, ["leader"])
    assert e.value.where == str(d / "leader.crt")
    before = (d / "leader.crt").read_bytes()
    assert certs.add(d, ["leader"], renew=True) == ["leader"]
    assert (d / "leader.crt").read_bytes() != before
    certs.check_identity(d, "leader")


def test_add_issues_only_what_is_missing(made):
    before = contents(made)
    assert certs.add(made, ["leader", "follower-7", "follower-7"]) == ["follower-7"]
    after = contents(made)
    assert {k: v for k, v in after.items() if not k.startswith("follower-7")} == before
    assert mode(made / "follower-7.key") == 0o600
    certs.check_identity(made, "follower-7")


def test_a_ca_outliving_leaf_is_cut_to_the_ca(tmp_path):
    ca_key, ca = certs.make_ca(days=10)
    _, leaf = certs.make_leaf("clock", ca_key, ca, days=365)
    assert leaf.not_valid_after_utc <= ca.not_valid_after_utc


def test_key_problems_are_reported(made):
    (made / "follower-1.key").chmod(0o644)
    shutil.copy(made / "follower-3.key", made / "follower-2.key")
    (made / "follower-4.key").unlink()
    st = {r.name: r.status for r in certs.show(made)}
    assert (st["follower-1"], st["follower-2"], st["follower-4"]) == (certs.KEY_EXPOSED, certs.KEY_MISMATCH,
                                                                      certs.KEY_MISSING)
    for name in ("follower-1", "follower-2", "follower-4"):
        with pytest.raises(ScenarioError) as e:
            certs.check_identity(made, name)
        assert e.value.where == str(made / f"{name}.key")


@pytest.mark.parametrize("case", ["ca exists", "not empty", "a file"])
def test_init_refuses_a_used_directory_and_writes_nothing(tmp_path, made, case):
    target = {"ca exists": made, "not empty": tmp_path / "busy", "a file": tmp_path / "f"}[case]
    if case == "not empty":
        target.mkdir()
        (target / "notes.txt").write_text("mine")
    if case == "a file":
        target.write_text("x")
    before = contents(target) if target.is_dir() else target.read_bytes()
    with pytest.raises(ScenarioError) as e:
        certs.init(target, ["clock"])
    assert e.value.where == str(target / CA_CERT if case == "ca exists" else target)
    assert (contents(target) if target.is_dir() else target.read_bytes()) == before


def test_bad_names_hosts_and_directories_are_errors_naming_them(tmp_path, made):
    with pytest.raises(ScenarioError) as e:
        certs.init(tmp_path / "n", ["clock", "follower-0"])
    assert e.value.where == "--name" and not (tmp_path / "n").exists()
    with pytest.raises(ScenarioError) as e:
        certs.init(tmp_path / "h", ["clock"], hosts=("bad host",))
    assert e.value.where == "--host" and not (tmp_path / "h").exists()
    with pytest.raises(ScenarioError) as e:
        certs.add(tmp_path / "none", ["clock"])
    assert e.value.where == str(tmp_path / "none")
    (made / "ca.key").unlink()
    with pytest.raises(ScenarioError) as e:
        certs.add(made, ["follower-9"])
    assert e.value.where == str(made / "ca.key")
    (made / CA_CERT).write_text("not a certificate")
    with pytest.raises(ScenarioError) as e:
        certs.show(made)
    assert e.value.where == str(made / CA_CERT)


# -- the command ---------------------------------------------------------------------------------


def test_the_command_round_trip_and_exit_codes(tmp_path, capsys):
    d = tmp_path / "c"
    assert poscon_main(["certs", "init", str(d), "--scenario", "paper", "--host", "10.1.2.3"]) == 0
    assert "7 certificates" in capsys.readouterr().err
    assert poscon_main(["certs", "show", str(d)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[:2] == ["name", "expires"]
    fingerprints = {r.name: r.fingerprint for r in certs.show(d)}
    for line, name in zip(out[1:], ["CA", "clock", "leader", *(f"follower-{i}" for i in range(1, 6))]):
        assert line.split()[0] == name and fingerprints[name] in line and line.rstrip().endswith("ok")

    assert poscon_main(["certs", "init", str(d), "--scenario", "paper"]) == 2
    assert f"{d / CA_CERT}: this directory already holds a CA" in capsys.readouterr().err
    assert poscon_main(["certs", "add", str(d), "--name", "follower-6"]) == 0
    assert "issued follower-6" in capsys.readouterr().err
    assert poscon_main(["certs", "add", str(d), "--name", "Follower-6"]) == 2
    assert poscon_main(["certs", "add", str(d)]) == 2
    assert "--scenario S or --name NAME" in capsys.readouterr().err
    assert poscon_main(["certs", "add", str(d), "--name", "clock", "--days", "0"]) == 2

    (d / "leader.key").chmod(0o640)
    assert poscon_main(["certs", "show", str(d)]) == 1
    captured = capsys.readouterr()
    assert "key readable by others" in captured.out and "not ok: leader" in captured.err
    assert poscon_main(["certs", "show", str(tmp_path / "nope")]) == 2


def test_certs_help_loads_no_cryptography_numpy_or_zenoh_and_defaults_agree():
    code = ("import contextlib, io\nfrom poscon.coordinator.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n    try:\n        main(['certs', 'init', '--help'])\n"
            "    except SystemExit:\n        pass")
    loaded = loaded_after(code)
    assert not {m for m in loaded if m.split(".")[0] in ("cryptography", "numpy", "zenoh")}
    assert certs_cmd.LEAF_DAYS == certs.LEAF_DAYS


def test_check_run_checks_every_process_and_names_the_first_missing_file(made, names):
    certs.check_run(made, names)
    (made / "follower-4.crt").unlink()
    with pytest.raises(ScenarioError) as e:
        certs.check_run(made, names)
    assert e.value.where == str(made / "follower-4.crt") and "poscon certs add" in str(e.value)
