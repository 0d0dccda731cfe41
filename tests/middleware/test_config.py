"""Layered configuration: file < environment < CLI, with errors that name file and field."""

from __future__ import annotations

from pathlib import Path

import pytest

from sarmesh.agents.common.runtime import AgentConfig
from sarmesh.errors import ConfigError, SessionError
from sarmesh.middleware import config
from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.session import build_zenoh_config

FILE = """
[mission]
id = "quake"
[zenoh]
listen = ["tcp/127.0.0.1:7450"]
multicast = false
[robot]
id = "segway-1"
type = "kinematic"
backend = "kinematic://"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


def test_file_then_env_then_cli(tmp_path: Path) -> None:
    path = write(tmp_path, FILE)
    cfg = config.load(AgentConfig, path, environ={})
    assert (cfg.mission.id, cfg.zenoh.mode, cfg.zenoh.listen) == ("quake", "router", ("tcp/127.0.0.1:7450",))
    env = {"SARMESH_ZENOH__MODE": "client", "SARMESH_ZENOH__CONNECT": "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447"}
    cfg = config.load(AgentConfig, path, environ=env)
    assert cfg.zenoh.mode == "client"
    assert cfg.zenoh.connect == ("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447")
    cfg = config.load(AgentConfig, path, environ=env, overrides=["zenoh.mode=peer", "zenoh.lease_ms=5000"])
    assert (cfg.zenoh.mode, cfg.zenoh.lease_ms) == ("peer", 5000)


def test_robot_defaults_to_router_mode_with_multicast() -> None:
    z = ZenohConfig()
    assert z.mode == "router" and z.multicast and z.lease_ms == 3000


@pytest.mark.parametrize(
    ("text", "shows"),
    [
        (FILE.replace('id = "segway-1"', 'id = "segway 1"'), "robot.id"),
        (FILE.replace("multicast = false", "multicast = false\nmulticats = true"), "zenoh.multicats"),
        (FILE.replace('listen = ["tcp/127.0.0.1:7450"]', 'listen = ["127.0.0.1:7450"]'), "not '<tcp"),
        (FILE.replace("[robot]", "[robot"), "not valid TOML"),
        (FILE.replace('[mission]\nid = "quake"', '[zenoh2]\nx = 1\n[mission]\nid = "quake"'), "zenoh2"),
    ],
)
def test_bad_files_name_the_field(tmp_path: Path, text: str, shows: str) -> None:
    with pytest.raises(ConfigError, match=shows):
        config.load(AgentConfig, write(tmp_path, text), environ={})


def test_missing_file_and_bad_override(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        config.load(AgentConfig, tmp_path / "nope.toml", environ={})
    with pytest.raises(ConfigError, match="not 'section.key=value'"):
        config.load(AgentConfig, write(tmp_path, FILE), environ={}, overrides=["zenoh.mode"])


def test_zenoh_settings_are_explicit_and_accepted_by_zenoh(tmp_path: Path) -> None:
    z = ZenohConfig(listen=("tcp/127.0.0.1:0",), multicast=False, lease_ms=2500, retry_max_ms=500)
    settings = config.zenoh_json(z)
    assert settings["scouting/multicast/enabled"] is False
    assert settings["transport/link/tx/lease"] == 2500
    assert settings["connect/retry"]["period_max_ms"] == 500
    build_zenoh_config(z)  # zenoh itself accepts every key
    assert '"lease": 2500' in config.zenoh_json5(z)


def test_tls_settings_reach_zenoh(tmp_path: Path) -> None:
    z = ZenohConfig(
        tls=config.TlsConfig(
            root_ca_certificate=tmp_path / "ca.pem", certificate=tmp_path / "r.pem", private_key=tmp_path / "r.key"
        ),
    )
    tls = config.zenoh_json(z)["transport/link/tls"]
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"].endswith("ca.pem")
    build_zenoh_config(z)


def test_zenoh_refusal_becomes_session_error() -> None:
    z = ZenohConfig(access_control={"enabled": "not-a-bool"})
    with pytest.raises(SessionError, match="access_control"):
        build_zenoh_config(z)


def test_shipped_deploy_configs_load() -> None:
    root = Path(__file__).resolve().parents[2] / "deploy"
    cfg = config.load(AgentConfig, root / "kinematic.toml", environ={})
    assert cfg.robot.type == "kinematic" and cfg.zenoh.mode == "router"
