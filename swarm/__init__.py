"""Distributed scaling control of rigid formations, as a Zenoh/MAVLink swarm middleware."""

__all__ = ["__version__"]
__version__ = "0.1.0"
