"""``sarmesh certs`` through ``add_commands`` on a fresh parser."""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import pytest

from sarmesh.security import acl, certs, cli


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers(dest="cmd"))
    args = parser.parse_args(argv)
    rc: int = args.func(args)
    return rc


def test_init_issue_show(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = str(tmp_path / "pki")
    assert run(["certs", "init", "--dir", d, "--mission", "quarry"]) == 0
    assert "mission CA for 'quarry'" in capsys.readouterr().out
    issue = ["certs", "issue", "--dir", d, "--role", "robot", "--id", "seg1"]
    rc = run([*issue, "--ip", "10.0.0.5,10.0.0.6", "--ip", "127.0.0.1", "--dns", "seg1.mesh"])
    assert rc == 0
    assert "SAN seg1, seg1.mesh, 10.0.0.5, 10.0.0.6, 127.0.0.1" in capsys.readouterr().out
    info = certs.describe(Path(d) / "seg1.pem")
    assert info.ip_addresses == ("10.0.0.5", "10.0.0.6", "127.0.0.1") and info.role == "robot"
    assert run(["certs", "show", f"{d}/seg1.pem", "--ca", f"{d}/ca.pem"]) == 0
    out = capsys.readouterr().out
    assert "subject CN  seg1" in out and "key usage   serverAuth, clientAuth" in out and "verified" in out
    assert "mission     quarry" in out


def test_errors_exit_1_with_the_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = str(tmp_path)
    assert run(["certs", "issue", "--dir", d, "--role", "ncc", "--id", "ncc"]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert run(["certs", "init", "--dir", d, "--mission", "m"]) == 0
    assert run(["certs", "init", "--dir", d, "--mission", "m"]) == 1
    assert "--force" in capsys.readouterr().err
    assert run(["certs", "issue", "--dir", d, "--role", "robot", "--id", "bad id"]) == 1
    assert "robot id 'bad id' has invalid character ' '" in capsys.readouterr().err
    other = tmp_path / "other"
    assert run(["certs", "init", "--dir", str(other), "--mission", "m"]) == 0
    assert run(["certs", "issue", "--dir", d, "--role", "robot", "--id", "seg1"]) == 0
    capsys.readouterr()
    assert run(["certs", "show", f"{d}/seg1.pem", "--ca", f"{other}/ca.pem"]) == 1
    assert "does not verify" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        run(["certs", "issue", "--dir", d, "--role", "admin", "--id", "x"])  # argparse choices


def test_acl_json_to_stdout_and_toml_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    expected = acl.build_access_control("quarry", ncc="base", robots=["a", "b"], operators=["op1"], relays=["a"])
    argv = ["certs", "acl", "--mission", "quarry", "--ncc", "base", "--robots", "a,b", "--operators", "op1"]
    assert run([*argv, "--relays", "a"]) == 0
    assert json.loads(capsys.readouterr().out) == {"access_control": expected}
    out = tmp_path / "acl.toml"
    assert run([*argv, "--relays", "a", "--out", str(out)]) == 0
    assert tomllib.loads(out.read_text()) == {"zenoh": {"access_control": expected}}
    assert run([*argv, "--robots", "a,base"]) == 1
    assert "'base' is both ncc and robot" in capsys.readouterr().err


def test_revoke_then_acl_and_issue_refuse_the_id(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = str(tmp_path)
    assert run(["certs", "init", "--dir", d, "--mission", "m"]) == 0
    assert run(["certs", "issue", "--dir", d, "--role", "robot", "--id", "seg2"]) == 0
    capsys.readouterr()
    assert run(["certs", "revoke", "--dir", d, "--id", "seg2", "--reason", "lost in the collapse"]) == 0
    assert "restart the routers" in capsys.readouterr().out
    assert run(["certs", "revoke", "--dir", d, "--id", "seg2"]) == 0  # idempotent
    (entry,) = json.loads((tmp_path / "revoked.json").read_text())["revoked"]
    assert entry["id"] == "seg2" and entry["reason"] == "lost in the collapse" and len(entry["sha256"]) == 64
    capsys.readouterr()
    acl_argv = ["certs", "acl", "--mission", "m", "--robots", "seg1,seg2"]
    assert run(acl_argv) == 0  # without --pki the list is not consulted
    capsys.readouterr()
    assert run([*acl_argv, "--pki", d]) == 1
    assert "['seg2'] revoked" in capsys.readouterr().err
    assert run(["certs", "acl", "--mission", "m", "--robots", "seg1", "--pki", d]) == 0
    capsys.readouterr()
    assert run(["certs", "issue", "--dir", d, "--role", "robot", "--id", "seg2", "--force"]) == 1
    assert "new id" in capsys.readouterr().err
    assert run(["certs", "revoke", "--dir", str(tmp_path / "nowhere"), "--id", "seg1"]) == 1
    (tmp_path / "revoked.json").write_text("[1, 2]")
    assert run([*acl_argv, "--pki", d]) == 1
    assert "revocation list" in capsys.readouterr().err
