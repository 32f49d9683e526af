"""One error root with a subclass per subsystem.

Every message names the offending key, agent, edge or value, so an operator can act on it.
"""

from __future__ import annotations

__all__ = [
    "SwarmError",
    "ScenarioError",
    "RigidityError",
    "DesignError",
    "ScalingError",
    "WireError",
    "TransportError",
    "NoAgentError",
    "UploadRefused",
    "VehicleError",
    "RecordingError",
    "LaunchError",
]


class SwarmError(Exception):
    """Root of every error this project raises on purpose."""


class ScenarioError(SwarmError):
    """A scenario file or value is invalid; the message names the key."""


class RigidityError(ScenarioError):
    """The desired shape is not (infinitesimally) rigid, or an agent is degenerate."""


class DesignError(SwarmError):
    """Motion parameters cannot be designed or do not produce what was asked."""


class ScalingError(ScenarioError):
    """A scaling signal is ill-posed (1 + s(t) <= 0 within the horizon, bad window...)."""


class WireError(SwarmError):
    """A payload does not decode into its message type; the message names the field."""


class TransportError(SwarmError):
    """Zenoh session, query or command failure."""


class NoAgentError(TransportError):
    """A query found no agent behind the key."""


class UploadRefused(TransportError):
    """An agent refused a configuration upload; carries the agent id and its reason."""

    def __init__(self, agent_id: int, reason: str) -> None:
        self.agent_id = agent_id
        self.reason = reason
        super().__init__(f"agent {agent_id} refused the configuration: {reason}")


class VehicleError(SwarmError):
    """The MAVLink vehicle is absent, refused a command, or misbehaves."""

    def __init__(self, message: str, *, result: int | None = None, command: int | None = None) -> None:
        self.result = result
        self.command = command
        super().__init__(message)


class RecordingError(SwarmError):
    """An MCAP file cannot be written, read or recovered."""


class LaunchError(SwarmError):
    """A multi-process run could not be started or a child failed."""
