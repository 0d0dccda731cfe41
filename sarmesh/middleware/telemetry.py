"""Telemetry publish/subscribe helpers."""

from __future__ import annotations

from collections.abc import Callable

from sarmesh.middleware import keys
from sarmesh.middleware.session import Session, Subscription, undeclare_quietly
from sarmesh.schemas.codec import encode
from sarmesh.schemas.robot import Telemetry


class TelemetryPublisher:
    """Publishes one robot's telemetry. Drops under congestion: a newer sample is coming anyway."""

    def __init__(self, session: Session, robot_id: str) -> None:
        self.robot_id = keys.validate_id(robot_id, "robot id")
        self._pub = session.publisher(keys.telemetry(session.mission, robot_id), drop_when_congested=True)

    def publish(self, telemetry: Telemetry) -> None:
        """Encode and send; the payload's robot id must be this publisher's."""
        if telemetry.robot_id != self.robot_id:
            raise ValueError(f"telemetry for {telemetry.robot_id!r} on the publisher of {self.robot_id!r}")
        self._pub.put(encode(telemetry))

    def close(self) -> None:
        """Undeclare. Idempotent."""
        pub, self._pub = self._pub, None
        undeclare_quietly(pub)


def subscribe_telemetry(
    session: Session, handler: Callable[[Telemetry, str], None], robot_id: str = "*"
) -> Subscription:
    """Decoded telemetry of one robot (or all); foreign and garbage payloads are counted and dropped."""
    key = keys.telemetry_all(session.mission) if robot_id == "*" else keys.telemetry(session.mission, robot_id)
    return session.subscribe(key, Telemetry, handler)
