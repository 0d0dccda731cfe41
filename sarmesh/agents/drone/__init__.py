"""MAVLink drone (ArduCopter-class autopilot): pure codec, pymavlink link, copter simulator, agent.

Importing this package registers the ``drone`` backend schemes; the link module (and with it
pymavlink) is imported only when a URL is opened through :func:`sarmesh.middleware.backends.load`.
"""

from __future__ import annotations

from sarmesh.middleware import backends

for _scheme in ("udp", "udpout", "udpin", "tcp", "serial", "sim"):
    backends.register("drone", _scheme, "sarmesh.agents.drone.link:MavlinkLink")
