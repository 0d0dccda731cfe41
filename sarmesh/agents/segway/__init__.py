"""Segway RMP 200/400 over CAN: pure codec, python-can link, simulator (and the agent on top).

Importing this package registers the ``segway`` backend schemes; the link module (and with it
python-can) is imported only when a URL is opened through :func:`sarmesh.middleware.backends.load`.
"""

from __future__ import annotations

from sarmesh.middleware import backends

for _scheme in ("socketcan", "socketcand", "virtual", "sim"):
    backends.register("segway", _scheme, "sarmesh.agents.segway.link:SegwayLink")
