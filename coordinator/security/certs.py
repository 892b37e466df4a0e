"""The certificates of ``--secure`` runs, as files: one CA and, per process, a key pair and a
certificate whose common name is the process name (``clock``, ``leader``, ``follower-<i>``: the
ACL's subjects, ``shared/transport/acl.py``).

Layout of DIR (0700)::

    ca.crt            the CA certificate: every process trusts it (copy it to every host)
    ca.key            the CA's private key (0600): needed only to issue more (``add``); keep it
                      on the machine that runs ``poscon certs``
    <name>.crt        the certificate of process <name>, signed by the CA
    <name>.key        its private key (0600): only the host that runs <name> needs it

Keys are ECDSA P-256. Every process both listens and connects, so each certificate is valid for
TLS server and client use; its subjectAltName holds IP 127.0.0.1 and the ``--host`` names and
addresses given (Zenoh checks the listener's name when it connects). Pure file logic: the CLI
shell is ``coordinator/commands/certs.py``. Every problem is a ``ScenarioError`` naming the file.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from poscon.shared.atomic import atomic_target
from poscon.shared.errors import ScenarioError
from poscon.shared.transport.acl import NAME_RE
from poscon.shared.transport.options import CA_CERT, identity_files

CA_KEY = "ca.key"
CA_DAYS = 3650
"""Validity of a CA: long, since replacing it means reissuing every certificate."""
LEAF_DAYS = 365
"""Default validity of a process certificate (``--days``); never beyond the CA's."""
LOOPBACK = "127.0.0.1"
ORGANIZATION = "poscon"

OK = "ok"
EXPIRED = "expired"
NOT_YET_VALID = "not yet valid"
FOREIGN_CA = "foreign CA"
KEY_MISSING = "key missing"
KEY_MISMATCH = "key mismatch"
KEY_EXPOSED = "key readable by others"


@dataclass(frozen=True)
class CertInfo:
    """One certificate of a DIR as ``show`` reports it."""

    name: str
    """Process name (common name), or ``CA``."""
    path: Path
    not_after: dt.datetime
    """End of validity (UTC)."""
    fingerprint: str
    """SHA-256 of the DER certificate, hex."""
    status: str
    """``ok`` or what is wrong (``expired``, ``foreign CA``, ...)."""


def _now(now: dt.datetime | None) -> dt.datetime:
    return now if now is not None else dt.datetime.now(dt.timezone.utc)


def check_name(name: str) -> str:
    if not NAME_RE.match(name):
        raise ScenarioError("--name", f"{name!r} is not a process name (clock, leader, router or follower-<id>)")
    return name


# -- making ------------------------------------------------------------------------------------


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _alt_names(hosts: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in dict.fromkeys((LOOPBACK, *hosts)):  # in order, once each
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not h or any(c.isspace() for c in h) or "/" in h:
                raise ScenarioError("--host", f"{h!r} is neither an IP address nor a host name") from None
            out.append(x509.DNSName(h))
    return out


def _builder(subject: x509.Name, issuer: x509.Name, public: ec.EllipticCurvePublicKey,
             start: dt.datetime, days: int) -> x509.CertificateBuilder:
    # a minute back: a host whose clock is slightly behind still accepts a fresh certificate
    begin = start - dt.timedelta(minutes=1)
    return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(public)
            .serial_number(x509.random_serial_number()).not_valid_before(begin)
            .not_valid_after(start + dt.timedelta(days=days))
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False))


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def make_ca(now: dt.datetime | None = None, days: int = CA_DAYS) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A fresh CA; its common name carries a random tag, so two CAs never share a name."""
    key, start = _key(), _now(now)
    name = _name(f"poscon CA {secrets.token_hex(4)}")
    cert = (_builder(name, name, key.public_key(), start, days)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_leaf(name: str, ca_key: ec.EllipticCurvePrivateKey, ca: x509.Certificate, hosts: Sequence[str] = (),
              days: int = LEAF_DAYS, now: dt.datetime | None = None
              ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A key pair and a certificate for process ``name``, signed by ``ca``, valid ``days`` days
    but never past the CA."""
    key, start = _key(), _now(now)
    days = max(0, min(days, (ca.not_valid_after_utc - start).days))
    ca_ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (_builder(_name(check_name(name)), ca.subject, key.public_key(), start, days)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(_alt_names(hosts)), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


# -- files -------------------------------------------------------------------------------------


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _write(path: Path, data: bytes, mode: int) -> None:
    """Atomically, created with ``mode`` (a key is never readable by others, not even briefly)."""
    with atomic_target(path) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        try:
            os.fchmod(fd, mode)  # the umask may have taken bits off a certificate's 0644
            os.write(fd, data)
        finally:
            os.close(fd)


def write_pair(d: Path, name: str, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
    crt, key_path = identity_files(d, name)
    _write(key_path, _pem_key(key), 0o600)
    _write(crt, cert.public_bytes(serialization.Encoding.PEM), 0o644)


def read_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise ScenarioError(str(path), "no such certificate file") from None
    except (OSError, ValueError) as e:
        raise ScenarioError(str(path), f"not a PEM certificate ({e})") from None


def _read_key(path: Path) -> ec.EllipticCurvePrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except FileNotFoundError:
        raise ScenarioError(str(path), "no such private key file") from None
    except (OSError, ValueError, TypeError) as e:
        raise ScenarioError(str(path), f"not an unencrypted PEM private key ({e})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ScenarioError(str(path), "not an ECDSA private key")
    return key


def load_ca(d: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """The CA of DIR, key and certificate, both present and matching."""
    ca, key = read_cert(d / CA_CERT), _read_key(d / CA_KEY)
    if _public_der(key) != _public_der(ca):
        raise ScenarioError(str(d / CA_KEY), f"is not the key of {d / CA_CERT}")
    return key, ca


def _public_der(obj: ec.EllipticCurvePrivateKey | x509.Certificate) -> bytes:
    pub = obj.public_key()
    return pub.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)


def init(d: Path, names: Sequence[str], hosts: Sequence[str] = (), days: int = LEAF_DAYS,
         now: dt.datetime | None = None) -> list[Path]:
    """Create DIR (0700; it may exist if empty), a CA and a key pair + certificate per name.
    Returns the files written. Everything is made in memory first: a refusal writes nothing."""
    if d.exists():
        if (d / CA_CERT).exists():
            raise ScenarioError(str(d / CA_CERT), "this directory already holds a CA: add certificates with "
                                "poscon certs add, or init another directory")
        if not d.is_dir():
            raise ScenarioError(str(d), "exists and is not a directory")
        if any(d.iterdir()):
            raise ScenarioError(str(d), "exists and is not empty: init needs a new or empty directory")
    names = list(dict.fromkeys(check_name(n) for n in names))
    ca_key, ca = make_ca(now)
    pairs = [(n, *make_leaf(n, ca_key, ca, hosts, days, now)) for n in names]
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    d.chmod(0o700)
    _write(d / CA_KEY, _pem_key(ca_key), 0o600)
    _write(d / CA_CERT, ca.public_bytes(serialization.Encoding.PEM), 0o644)
    for n, key, cert in pairs:
        write_pair(d, n, key, cert)
    return [d / CA_KEY, d / CA_CERT, *(p for n in names for p in identity_files(d, n))]


def add(d: Path, names: Sequence[str], hosts: Sequence[str] = (), days: int = LEAF_DAYS, renew: bool = False,
        now: dt.datetime | None = None) -> list[str]:
    """Issue certificates for the ``names`` DIR lacks (all of them with ``renew``). A name whose
    certificate is there and ``ok`` is skipped; one that is there but not ok is an error naming
    its file unless ``renew``. Returns the names issued."""
    if not d.is_dir():
        raise ScenarioError(str(d), "no such directory (create it with: poscon certs init DIR --scenario S)")
    ca_key, ca = load_ca(d)
    todo = []
    for n in dict.fromkeys(check_name(x) for x in names):
        crt, _ = identity_files(d, n)
        if crt.exists() and not renew:
            st = status(d, n, ca, now)
            if st != OK:
                raise ScenarioError(str(crt), f"exists and is {st}: reissue it with --renew")
            continue
        todo.append(n)
    pairs = [(n, *make_leaf(n, ca_key, ca, hosts, days, now)) for n in todo]
    for n, key, cert in pairs:
        write_pair(d, n, key, cert)
    return todo


# -- checking ----------------------------------------------------------------------------------


def fingerprint(cert: x509.Certificate) -> str:
    return cert.fingerprint(hashes.SHA256()).hex()


def _validity(cert: x509.Certificate, now: dt.datetime) -> str:
    if now > cert.not_valid_after_utc:
        return EXPIRED
    if now < cert.not_valid_before_utc:
        return NOT_YET_VALID
    return OK


def status(d: Path, name: str, ca: x509.Certificate, now: dt.datetime | None = None) -> str:
    """``ok``, or the first thing wrong with process ``name``'s certificate and key in DIR
    (``ScenarioError`` if the certificate cannot be read)."""
    crt, key_path = identity_files(d, name)
    cert = read_cert(crt)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        return FOREIGN_CA
    validity = _validity(cert, _now(now))
    if validity != OK:
        return validity
    if not key_path.is_file():
        return KEY_MISSING
    if stat.S_IMODE(key_path.stat().st_mode) & 0o077:
        return KEY_EXPOSED
    if _public_der(_read_key(key_path)) != _public_der(cert):
        return KEY_MISMATCH
    return OK


def _common_name(cert: x509.Certificate) -> str:
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(cns[0].value) if cns else ""


def show(d: Path, now: dt.datetime | None = None) -> list[CertInfo]:
    """The CA, then every process certificate of DIR (by name), each with its status."""
    if not d.is_dir():
        raise ScenarioError(str(d), "no such directory")
    ca = read_cert(d / CA_CERT)
    at = _now(now)
    out = [CertInfo("CA", d / CA_CERT, ca.not_valid_after_utc, fingerprint(ca), _validity(ca, at))]
    for crt in sorted(d.glob("*.crt"), key=lambda p: _order(p.stem)):
        if crt.name == CA_CERT or not NAME_RE.match(crt.stem):
            continue
        cert = read_cert(crt)
        st = status(d, crt.stem, ca, at)
        if st == OK and _common_name(cert) != crt.stem:
            st = f"common name {_common_name(cert)!r}"
        out.append(CertInfo(crt.stem, crt, cert.not_valid_after_utc, fingerprint(cert), st))
    return out


def _order(name: str) -> tuple[int, int, str]:
    if name.startswith("follower-") and name[9:].isdigit():
        return (2, int(name[9:]), name)
    return ({"clock": 0, "leader": 1}.get(name, 3), 0, name)


def check_identity(d: Path, name: str, now: dt.datetime | None = None) -> None:
    """``ScenarioError`` naming the file unless process ``name`` can take part in a --secure run
    with DIR: the CA valid, its certificate present, signed by that CA, valid now, with its key."""
    ca = read_cert(d / CA_CERT)
    if _validity(ca, _now(now)) != OK:
        raise ScenarioError(str(d / CA_CERT), f"the CA certificate is {_validity(ca, _now(now))} "
                            f"(valid {ca.not_valid_before_utc:%Y-%m-%d} to {ca.not_valid_after_utc:%Y-%m-%d})")
    crt, key_path = identity_files(d, name)
    if not crt.is_file():
        raise ScenarioError(str(crt), f"no certificate for {name} (make it with: poscon certs add {d} --name {name})")
    st = status(d, name, ca, now)
    if st != OK:
        path = key_path if st.startswith("key") else crt
        hint = " (reissue it with: poscon certs add --renew)" if st in (EXPIRED, FOREIGN_CA, NOT_YET_VALID) else ""
        raise ScenarioError(str(path), f"the certificate of {name}: {st}{hint}")


def check_run(d: Path, names: Iterable[str], now: dt.datetime | None = None) -> None:
    """``check_identity`` for every process of a run (the launcher's check before it starts any)."""
    for n in names:
        check_identity(d, n, now)
