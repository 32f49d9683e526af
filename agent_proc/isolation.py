"""An agent cut off from Zenoh and back (issue 16's `isolate` / `rejoin` faults; part of Agent).

`swarm run` asks by signal (SIGUSR1 isolate, SIGUSR2 rejoin, agent_proc.__main__): the handler
only sets IsolationSwitch.wanted; the control loop acts on it between ticks (Agent.tick, and the
lockstep loop's wait for telemetry, where it stands at a fault gate).

Isolate: every Zenoh endpoint is swapped for OFFLINE (publishes nothing, hears nothing), the own
state's publisher included (StateExchange.detach: the MAVLink reader thread publishes through
it), and a helper thread undeclares the old endpoints and closes the session: the peers see the
agent leave (its liveliness token goes with the session). The MAVLink link stays: the agent
keeps ticking and commanding its vehicle on what it last heard, as a process whose neighbours
all fell silent does (they are lost: it coasts on its last command of the law for their
setpoint-loss time, then holds; the fleet-wide pause does the same on the other side).

Rejoin: the helper thread opens a new session with the same options (SessionSlot; it takes
~0.5 s, which the control loop must not wait), then the loop declares every endpoint again
(Agent._declare_endpoints) and the agent is back like a process whose lease ran out and came
back: its token returns, its states, wishes and statuses go out again, and the fleet resumes
through the fleet-wide pause (or, with [recovery] reform, the ground station takes it back at
its next switch). Nothing is done in a signal handler or a Zenoh callback.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from swarm.net import transport

if TYPE_CHECKING:
    from agent_proc.agent import Agent

__all__ = ["OFFLINE", "Isolation", "IsolationSwitch", "SessionSlot", "ENDPOINTS", "ISOLATE_SIGNAL", "REJOIN_SIGNAL"]

_log = logging.getLogger("agent")

ISOLATE_SIGNAL = signal.SIGUSR1
REJOIN_SIGNAL = signal.SIGUSR2

# The Agent's attributes that are Zenoh endpoints (declared by Agent._declare_endpoints).
ENDPOINTS = (
    "control_pub", "status_pub", "config_pub", "commands", "liveliness", "token", "queryable",
    "pause_pub", "pause_in",
)


class _Offline:
    """Stands in for every endpoint while isolated: puts go nowhere, nothing is heard."""

    def put(self, *_args: object) -> None:
        return None

    put_bytes = put

    def drain(self) -> list[Any]:
        return []

    def alive(self) -> set[str]:
        return set()

    def events(self) -> list[Any]:
        return []

    def ack(self, *_args: object, **_kw: object) -> None:
        return None

    def wait(self, timeout_s: float) -> bool:
        return False

    def close(self) -> None:
        return None

    def undeclare(self) -> None:
        return None


OFFLINE = _Offline()


class IsolationSwitch:
    """What the launcher asked for (written by a signal handler: one attribute, nothing else)."""

    def __init__(self) -> None:
        self.wanted = False


class SessionSlot:
    """The agent's Zenoh session, which an isolation closes and a rejoin opens again with the
    same options (a context manager: leaving it closes the current one)."""

    def __init__(self, opts: transport.ZenohOptions, *, lease_ms: int | None) -> None:
        self.opts = opts
        self.lease_ms = lease_ms
        self.session: Any = None

    def open(self) -> Any:
        self.session = transport.open_session(self.opts, lease_ms=self.lease_ms)
        return self.session

    def close(self) -> None:
        session, self.session = self.session, None
        if session is not None:
            session.close()

    def __enter__(self) -> SessionSlot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Isolation:
    """Agent's isolate / rejoin methods (a mixin: it uses the Agent's state)."""

    isolated = False
    _isolation: IsolationSwitch | None = None
    _slot: SessionSlot | None = None
    _isolation_worker: threading.Thread | None = None
    _isolation_opened: Any = None
    _isolation_error = ""

    def _isolation_step(self: Agent) -> None:
        """Carry out what the launcher asked, once the previous change has finished (called by
        the control loop between ticks; never blocks)."""
        switch = self._isolation
        if switch is None:
            return
        worker = self._isolation_worker
        if worker is not None:
            if worker.is_alive():
                return
            self._isolation_worker = None
            if not self.isolated or self._isolation_opened is None:
                if self._isolation_error:
                    _log.error("rejoin failed: %s (trying again)", self._isolation_error)
                    self._isolation_error = ""
                return
            self._reattach(self._isolation_opened)
            self._isolation_opened = None
        if switch.wanted == self.isolated:
            return
        if switch.wanted:
            self._isolate()
        else:
            self._background(self._open_again, "zenoh-rejoin")

    def _background(self: Agent, body: Callable[[], None], name: str) -> None:
        self._isolation_worker = threading.Thread(target=body, name=name, daemon=True)
        self._isolation_worker.start()

    def _isolate(self: Agent) -> None:
        started = time.monotonic()
        old_states = self.states.detach(OFFLINE)
        old_endpoints, self._endpoints = self._endpoints, contextlib.ExitStack()
        for name in ENDPOINTS:
            setattr(self, name, OFFLINE)
        self.isolated = True
        _log.warning("isolated: Zenoh session closed, every endpoint released; the vehicle is"
                     " still commanded (no neighbours heard)")
        slot = self._slot

        def release() -> None:
            for closable in (*old_states, old_endpoints):
                try:
                    closable.close()
                except Exception as exc:  # zenoh's own error: every release is tried
                    _log.debug("isolate, release: %r", exc)
            if slot is not None:
                try:
                    slot.close()
                except Exception as exc:
                    _log.warning("isolate, session close: %r", exc)
            _log.info("isolate: released in %.3f s", time.monotonic() - started)

        self._background(release, "zenoh-isolate")

    def _open_again(self: Agent) -> None:
        """The helper thread: a new session with the same options (the loop declares on it)."""
        assert self._slot is not None
        started = time.monotonic()
        try:
            self._isolation_opened = self._slot.open()
        except Exception as exc:
            self._isolation_opened = None
            self._isolation_error = str(exc)
            time.sleep(1.0)  # then the loop tries again
            return
        _log.info("rejoin: new Zenoh session in %.3f s", time.monotonic() - started)

    def _reattach(self: Agent, session: Any) -> None:
        self.session = session
        self.states.attach(session)
        self._endpoints = self._declare_endpoints(session)
        self.isolated = False
        _log.warning("rejoined: endpoints declared again on a new session")
        self._publish_status(force=True)
