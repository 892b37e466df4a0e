"""``poscon certs``: the certificates of ``--secure`` runs (a CA and one per process).

    poscon certs init DIR --scenario S [--host H ...] [--days D]   a new CA and every process's pair
    poscon certs add DIR (--scenario S | --name N ...) [--host H ...] [--days D] [--renew]
    poscon certs show DIR                                           name, expiry, fingerprint, status

Process names: clock, leader, follower-<id> (the certificates' common names, which the run's
access-control list knows). See deploy/SECURITY.md for what they protect and how to deploy them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from poscon.shared.cli.exits import EXIT_FAILED, EXIT_OK
from poscon.shared.errors import ScenarioError

LEAF_DAYS = 365  # certs.LEAF_DAYS, repeated so that --help imports no cryptography (a test checks they agree)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poscon certs", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    for action, text in (("init", "create DIR (0700), a CA and a key pair + certificate per process"),
                         ("add", "issue certificates DIR lacks (new followers), or reissue them (--renew)")):
        a = sub.add_parser(action, help=text, description=text)
        a.add_argument("dir", type=Path, metavar="DIR")
        a.add_argument("--scenario", help="every process of this scenario (file or built-in name): clock, "
                                          "leader, follower-<id> for each follower")
        a.add_argument("--name", action="append", default=[], metavar="NAME",
                       help="a process name (clock, leader, follower-<id>; repeatable)")
        a.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                       help="a host name or address the processes listen on, besides 127.0.0.1 (repeatable)")
        a.add_argument("--days", type=int, default=LEAF_DAYS,
                       help=f"validity of each certificate in days (default {LEAF_DAYS}; never past the CA's)")
        if action == "add":
            a.add_argument("--renew", action="store_true",
                           help="reissue the named certificates even if they exist (e.g. expired)")
    s = sub.add_parser("show", help="list DIR's certificates: name, expiry, fingerprint, status",
                       description="List DIR's certificates; exit 1 if any is not ok.")
    s.add_argument("dir", type=Path, metavar="DIR")
    return p


def _names(args: argparse.Namespace) -> list[str]:
    names: list[str] = []
    if args.scenario is not None:
        from poscon.shared.model.load import load_scenario
        from poscon.shared.transport.acl import process_names

        names += process_names(load_scenario(args.scenario))
    names += args.name
    if not names:
        raise ScenarioError(f"poscon certs {args.action}", "name the processes: --scenario S or --name NAME")
    if args.days < 1:
        raise ScenarioError("--days", f"must be >= 1, found {args.days}")
    return names


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from poscon.coordinator.security import certs

    if args.action == "show":
        rows = certs.show(args.dir)
        table = [("name", "expires (UTC)", "SHA-256 fingerprint", "status")]
        table += [(r.name, f"{r.not_after:%Y-%m-%d %H:%M}", r.fingerprint, r.status) for r in rows]
        widths = [max(len(row[c]) for row in table) for c in range(3)]
        for row in table:
            print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)) + "  " + row[3])
        bad = [r.name for r in rows if r.status != certs.OK]
        if bad:
            print(f"poscon certs: not ok: {', '.join(bad)}", file=sys.stderr)
            return EXIT_FAILED
        return EXIT_OK
    names = _names(args)
    if args.action == "init":
        written = certs.init(args.dir, names, args.host, args.days)
        print(f"wrote {args.dir}: a CA and {len(written) // 2 - 1} certificates "
              f"({', '.join(dict.fromkeys(names))})", file=sys.stderr)
    else:
        issued = certs.add(args.dir, names, args.host, args.days, renew=args.renew)
        kept = [n for n in dict.fromkeys(names) if n not in issued]
        print(f"{args.dir}: issued {', '.join(issued) or 'none'}"
              + (f"; kept (already ok) {', '.join(kept)}" if kept else ""), file=sys.stderr)
    return EXIT_OK
