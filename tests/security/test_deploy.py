"""deploy/tls: the example configs load through the real config models, and the example policy is current."""

from __future__ import annotations

import tomllib
from pathlib import Path

from pydantic import BaseModel

from sarmesh.agents.common.runtime import AgentConfig
from sarmesh.middleware import config as cfgmod
from sarmesh.middleware.session import build_zenoh_config
from sarmesh.ncc.service import NccConfig
from sarmesh.security import acl
from sarmesh.vision.mesh_link import VisionFile

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "tls"
EXAMPLE = acl.build_access_control(
    "quarry", ncc="ncc", robots=["segway-1", "segway-2", "drone-1"], operators=["alice"], relays=["segway-1"]
)


def test_example_policy_is_what_the_builder_makes() -> None:
    doc = tomllib.loads((DEPLOY / "acl-quarry.toml").read_text())
    assert doc == {"zenoh": {"access_control": EXAMPLE}}


def test_example_configs_with_the_policy_appended_load_and_build(tmp_path: Path) -> None:
    policy = (DEPLOY / "acl-quarry.toml").read_text()
    models: list[tuple[str, type[BaseModel]]] = [
        ("segway-tls.toml", AgentConfig),
        ("ncc-tls.toml", NccConfig),
        ("vision-segway-tls.toml", VisionFile),
    ]
    for name, model in models:
        node = tmp_path / name
        node.write_text((DEPLOY / name).read_text() + "\n" + policy)
        z = getattr(cfgmod.load(model, node), "zenoh", None)
        assert z is not None and z.tls is not None and z.tls.enable_mtls
        assert all(ep.startswith("tls/") for ep in (*z.listen, *z.connect)), name
        assert z.access_control == EXAMPLE
        build_zenoh_config(z)  # Zenoh accepts every key (the files themselves are read at open)
