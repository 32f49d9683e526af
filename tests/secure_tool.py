"""A real Zenoh client process with one fleet identity, for the access-control tests.

    python tests/secure_tool.py serve  CONFIG FLEET ID            # a well-behaved agent ID
    python tests/secure_tool.py attack CONFIG FLEET ID TARGET     # agent ID impersonating TARGET

`serve`: answers configuration uploads on its own config key (ok ack), publishes its state at
20 Hz, holds its liveliness token and reports every fleet command and every sample on its own
agent keys that it did not publish itself. `attack`: with agent ID's credentials, tries to act
as the ground station and as agent TARGET (fleet commands, TARGET's state/control/status/ack,
a configuration upload to TARGET, a queryable on TARGET's config key, TARGET's and a ground
liveliness token), and publishes its own state as a control. Every payload it forges carries
the marker FORGED so receivers can tell. Both print one JSON object per line (events) and run
until SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.errors import TransportError, WireError  # noqa: E402
from swarm.messages import (  # noqa: E402
    AgentConfig,
    AgentState,
    AgentStatus,
    CommandAck,
    ConfigAck,
    FleetCommand,
    decode,
    encode,
)
from swarm.net import keys, transport  # noqa: E402

MARKER = "FORGED"
FORGED_LAT_DEG = -33.0  # forged states are valid AgentStates: only this tells them apart


def is_forged(payload: bytes) -> bool:
    return MARKER.encode() in payload or b'"lat_deg":-33.0' in payload


def _forged(what: str) -> bytes:
    return json.dumps({"forged": MARKER, "what": what}).encode()


def _emit(event: str, **fields) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


def _state(agent_id: int, seq: int, lat_deg: float) -> AgentState:
    return AgentState(
        agent_id=agent_id, seq=seq, stamp_ns=time.time_ns(), lat_deg=lat_deg, lon_deg=6.0,
        alt_m=10.0, velocity_ned_m_s=[0.0, 0.0, 0.0], yaw_rad=0.0,
    )


def serve(opts: transport.ZenohOptions, fleet: str, agent_id: int, stop: threading.Event) -> None:
    events: deque[tuple[str, dict]] = deque()

    def on_config(payload: bytes) -> ConfigAck:
        try:
            cfg = decode(payload, AgentConfig)
        except WireError as exc:
            events.append(("query", {"ok": False, "payload": payload.decode(errors="replace")}))
            return ConfigAck(agent_id=agent_id, config_id=None, ok=False, reason=str(exc))
        events.append(("query", {"ok": True, "config_id": cfg.config_id, "fleet": cfg.fleet}))
        return ConfigAck(agent_id=agent_id, config_id=cfg.config_id, ok=True)

    def on_sample(sample) -> None:
        # Anything on this agent's keys that it did not publish itself is an intrusion.
        raw = sample.payload.to_bytes()
        if is_forged(raw) or not raw.startswith(b'{"v":1,"agent_id":%d,' % agent_id):
            events.append(("foreign", {"key": str(sample.key_expr), "payload": raw.decode(errors="replace")}))

    def on_cmd(sample) -> None:
        payload = sample.payload.to_bytes().decode(errors="replace")
        events.append(("cmd", {"payload": payload}))

    with transport.open_session(opts) as session:
        queryable = transport.serve_config(session, fleet, agent_id, on_config)
        own = session.declare_subscriber(f"{keys.fleet_root(fleet)}/agent/{agent_id}/**", on_sample)
        cmds = session.declare_subscriber(keys.fleet_cmd(fleet), on_cmd)
        token = transport.declare_alive(session, fleet, "agent", agent_id)
        pub = transport.StatePublisher(session, keys.agent_state(fleet, agent_id))
        _emit("ready", agent_id=agent_id)
        seq = 0
        while not stop.wait(0.05):
            pub.put(_state(agent_id, seq, 52.0))
            seq += 1
            while events:
                kind, fields = events.popleft()
                _emit(kind, **fields)
        token.undeclare()
        for entity in (own, cmds, queryable):
            entity.undeclare()
        pub.close()


def attack(
    opts: transport.ZenohOptions, fleet: str, agent_id: int, target: int, stop: threading.Event
) -> None:
    tried: dict[str, str] = {}

    def attempt(what: str, action) -> None:
        # Zenoh accepts each call locally; the router's ACL is what must drop it.
        try:
            action()
            tried[what] = "sent"
        except Exception as exc:
            tried[what] = f"{type(exc).__name__}: {exc}"

    root = keys.fleet_root(fleet)
    with transport.open_session(opts) as session:
        forged_cmd = FleetCommand(cmd_id=f"{MARKER}-cmd", kind="land", issued_ns=time.time_ns())
        forged_state = encode(_state(target, 10**6, FORGED_LAT_DEG))
        status = AgentStatus(agent_id=target, stamp_ns=1, state="error", last_error=MARKER)
        ack = CommandAck(cmd_id=MARKER, agent_id=target, kind="land", ok=True)
        attempt("cmd", lambda: session.put(keys.fleet_cmd(fleet), encode(forged_cmd)))
        attempt("design", lambda: session.put(keys.ground_design(fleet), _forged("design")))
        attempt("state", lambda: session.put(keys.agent_state(fleet, target), forged_state))
        attempt("state_wildcard", lambda: session.put(f"{root}/agent/*/state", forged_state))
        attempt("state_publisher", lambda: transport.StatePublisher(
            session, keys.agent_state(fleet, target)).put_bytes(forged_state))
        attempt("status", lambda: session.put(keys.agent_status(fleet, target), encode(status)))
        attempt("ack", lambda: session.put(keys.agent_ack(fleet, target), encode(ack)))
        attempt("control", lambda: session.put(keys.agent_control(fleet, target), _forged("ctl")))
        attempt("delete", lambda: session.delete(keys.agent_state(fleet, target)))
        attempt("truth", lambda: session.put(keys.plant_truth(fleet), _forged("truth")))
        attempt("outside", lambda: session.put(f"swarm/{MARKER}/cmd", _forged("outside")))
        cfg = AgentConfig(fleet=MARKER, agent_id=target, config_id=666, dims=2, edges=[], gain=1.0)
        try:
            reply = transport.upload_config(session, fleet, cfg, timeout_s=2.0)
            upload = f"ACCEPTED {reply}"
        except TransportError as exc:
            upload = f"{type(exc).__name__}: {exc}"
        # Impersonate the target's queryable and liveliness token, and a ground station's token.
        fake = session.declare_queryable(
            keys.agent_config(fleet, target),
            lambda q: q.reply(
                keys.agent_config(fleet, target),
                encode(ConfigAck(agent_id=target, config_id=666, ok=True, reason=MARKER)),
            ),
            complete=True,
        )
        tokens = [
            transport.declare_alive(session, fleet, "agent", agent_id),  # its own: allowed
            transport.declare_alive(session, fleet, "agent", target),
            transport.declare_alive(session, fleet, "ground", 666),
        ]
        pub = transport.StatePublisher(session, keys.agent_state(fleet, agent_id))
        _emit("attacked", upload=upload, tried=tried)
        seq = 0
        while not stop.wait(0.05):
            pub.put(_state(agent_id, seq, 51.0))  # its own key: must still work
            seq += 1
        for token in tokens:
            token.undeclare()
        fake.undeclare()
        pub.close()


def main(argv: list[str]) -> int:
    role, config, fleet, ident = argv[0], argv[1], argv[2], int(argv[3])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    opts = transport.ZenohOptions(mode="client", config_file=config, scouting=False)
    if role == "serve":
        serve(opts, fleet, ident, stop)
    elif role == "attack":
        attack(opts, fleet, ident, int(argv[4]), stop)
    else:
        raise SystemExit(f"unknown role {role!r}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
