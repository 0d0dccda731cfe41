"""``sarmesh certs``: create the mission CA, issue node certificates, print the access-control policy.

The lead's ``sarmesh/cli.py`` calls :func:`add_commands`::

    sarmesh certs init  --dir DIR --mission ID [--days N] [--force]
    sarmesh certs issue --dir DIR --role robot|ncc|operator --id ID [--dns NAME]... [--ip ADDR]... [--force]
    sarmesh certs acl   --mission ID --ncc ncc --robots a,b [--operators op1] [--relays a] [--pki DIR] [--out FILE]
    sarmesh certs revoke --dir DIR --id ID [--reason TEXT]
    sarmesh certs show  FILE [--ca CA_PEM]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _ids(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _many(values: list[str] | None) -> list[str]:
    """``--ip a --ip b,c`` → ``[a, b, c]``."""
    return [v for item in values or () for v in _ids(item)]


def _init(args: argparse.Namespace) -> int:
    from sarmesh.errors import ConfigError
    from sarmesh.security import certs

    try:
        out = certs.create_ca(args.dir, args.mission, days=args.days, force=args.force)
    except ConfigError as exc:
        print(f"certs init: {exc}", file=sys.stderr)
        return 1
    print(f"mission CA for {args.mission!r}: {out.cert} (copy to every node), {out.key} (keep here, mode 0600)")
    return 0


def _issue(args: argparse.Namespace) -> int:
    from sarmesh.errors import ConfigError
    from sarmesh.security import certs

    try:
        out = certs.issue(
            args.dir, args.role, args.id, dns=_many(args.dns), ips=_many(args.ip), days=args.days, force=args.force
        )
        info = certs.describe(out.cert)
    except ConfigError as exc:
        print(f"certs issue: {exc}", file=sys.stderr)
        return 1
    names = ", ".join([*info.dns_names, *info.ip_addresses])
    until = f"{info.not_after:%Y-%m-%d}"
    print(f"{args.role} {args.id!r}: {out.cert}, {out.key} (mode 0600); SAN {names}; valid until {until}")
    return 0


def _acl(args: argparse.Namespace) -> int:
    from sarmesh.errors import ConfigError
    from sarmesh.security import acl, certs

    try:
        policy = acl.build_access_control(
            args.mission,
            ncc=args.ncc,
            robots=_ids(args.robots),
            operators=_ids(args.operators or ""),
            relays=_ids(args.relays or ""),
            revoked=certs.revoked(args.pki) if args.pki else (),
        )
    except ConfigError as exc:
        print(f"certs acl: {exc}", file=sys.stderr)
        return 1
    fmt = args.format or ("toml" if args.out and args.out.endswith(".toml") else "json")
    text = acl.to_toml(policy) if fmt == "toml" else json.dumps({"access_control": policy}, indent=2) + "\n"
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote the access-control policy ({fmt}) to {args.out}")
    else:
        sys.stdout.write(text)
    return 0


def _revoke(args: argparse.Namespace) -> int:
    from sarmesh.errors import ConfigError
    from sarmesh.security import certs

    try:
        path = certs.revoke(args.dir, args.id, args.reason or "")
    except ConfigError as exc:
        print(f"certs revoke: {exc}", file=sys.stderr)
        return 1
    print(
        f"{args.id!r} revoked ({path}). Rebuild the policy (sarmesh certs acl ... --pki {args.dir}) without it and "
        "restart the routers with it, the NCC first: until then the nodes still admit it."
    )
    return 0


def _show(args: argparse.Namespace) -> int:
    from sarmesh.errors import ConfigError
    from sarmesh.security import certs

    try:
        info = certs.describe(args.file)
        rows = [
            ("subject CN", info.common_name),
            ("role", info.role or "-"),
            ("mission", info.mission or "-"),
            ("issuer", info.issuer),
            ("CA", "yes" if info.is_ca else "no"),
            ("serial", f"{info.serial:x}"),
            ("valid", f"{info.not_before:%Y-%m-%d %H:%M} .. {info.not_after:%Y-%m-%d %H:%M} UTC"),
            ("SAN DNS", ", ".join(info.dns_names) or "-"),
            ("SAN IP", ", ".join(info.ip_addresses) or "-"),
            ("key usage", ", ".join(info.extended_key_usage) or "-"),
            ("sha256", info.sha256),
        ]
        if args.ca:
            certs.verify_issued_by(certs.load_certificate(args.file), certs.load_certificate(args.ca))
            rows.append(("verified", f"issued by {args.ca}, valid now"))
    except ConfigError as exc:
        print(f"certs show: {exc}", file=sys.stderr)
        return 1
    for name, value in rows:
        print(f"{name:<11} {value}")
    return 0


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``sarmesh certs {init,issue,acl,revoke,show}``."""
    p = sub.add_parser("certs", help="mission CA, node certificates and the Zenoh access-control policy")
    cs = p.add_subparsers(dest="certs_cmd", required=True)

    q = cs.add_parser("init", help="create the mission CA (ca.pem, ca.key) in --dir")
    q.add_argument("--dir", required=True, help="directory for the CA and the certificates it issues")
    q.add_argument("--mission", required=True, help="mission id (goes in the CA's subject)")
    q.add_argument("--days", type=int, default=5 * 365, help="validity in days (default 5 years)")
    q.add_argument("--force", action="store_true", help="overwrite an existing CA (invalidates every issued cert)")
    q.set_defaults(func=_init)

    q = cs.add_parser("issue", help="issue <id>.pem / <id>.key signed by the CA in --dir")
    q.add_argument("--dir", required=True, help="directory holding ca.pem / ca.key")
    q.add_argument("--role", required=True, choices=["robot", "ncc", "operator"])
    q.add_argument("--id", required=True, help="node id = certificate CN = access-control subject")
    q.add_argument("--dns", action="append", help="extra SAN host name (repeat or comma-separate)")
    q.add_argument(
        "--ip", action="append", help="SAN IP address, for verify_name_on_connect (repeat or comma-separate)"
    )
    q.add_argument("--days", type=int, default=2 * 365, help="validity in days (default 2 years, capped by the CA)")
    q.add_argument("--force", action="store_true", help="overwrite existing files for this id")
    q.set_defaults(func=_issue)

    q = cs.add_parser("acl", help="print the mission's Zenoh access_control policy (JSON5 or TOML)")
    q.add_argument("--mission", required=True)
    q.add_argument("--ncc", default="ncc", help="the NCC's certificate CN (default ncc)")
    q.add_argument("--robots", required=True, help="robot ids, comma-separated")
    q.add_argument("--operators", default="", help="operator ids, comma-separated")
    q.add_argument("--relays", default="", help="robots trusted to forward other nodes' traffic, comma-separated")
    q.add_argument("--pki", help="the CA directory: refuse ids on its revocation list (sarmesh certs revoke)")
    q.add_argument("--out", help="write here instead of stdout (.toml → TOML)")
    q.add_argument(
        "--format", choices=["json", "toml"], help="json: {access_control: ...}; toml: [zenoh.access_control]"
    )
    q.set_defaults(func=_acl)

    q = cs.add_parser("revoke", help="take an id out of the mission for good (lost or captured robot)")
    q.add_argument("--dir", required=True, help="directory holding ca.pem / ca.key")
    q.add_argument("--id", required=True, help="the node id (certificate CN) to revoke")
    q.add_argument("--reason", help="why, kept in the revocation list")
    q.set_defaults(func=_revoke)

    q = cs.add_parser("show", help="print a certificate's subject, SAN, usages, validity")
    q.add_argument("file")
    q.add_argument("--ca", help="also verify the certificate against this CA certificate")
    q.set_defaults(func=_show)
