"""Random and mutated wire payloads, and a garbage spray over a whole fleet's key layout.

Mutations of valid encoded messages: bit flips, truncation, type swaps, huge numbers,
NaN/Infinity literals and NaN-as-null, unknown and dropped keys, wrong schema version, unknown
union tags, deep nesting, invalid UTF-8 and lone surrogates, duplicate keys, trailing bytes.
`mutate(payload, rng)` is shared by tests/test_fuzz_wire.py (under hypothesis) and by
`spray_garbage`, which the fleet-level test uses on a running fleet:

    from garbage import spray_garbage
    sent = spray_garbage(session, fleet, [1, 2, 3, 4], rounds=20)   # {key: payloads sent}

Every payload `spray_garbage` sends is refused by messages.decode for the type its key carries
(a mutation that happens to stay valid is not sent), so the fleet must count and drop all of
them and fly on unaffected; a valid-but-hostile message is an access-control matter, not
garbage.
"""

from __future__ import annotations

import json
import random
import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from swarm.errors import WireError
from swarm.messages import (
    AgentConfig,
    AgentState,
    AgentStatus,
    ClockSample,
    CommandAck,
    ConfigAck,
    ConfigEdge,
    ControlReport,
    DesignEdge,
    DesignRecord,
    EdgeReport,
    FleetCommand,
    FleetEvent,
    LockstepGate,
    LockstepGateReply,
    LoopTiming,
    MuComponents,
    NeighbourInput,
    PauseWish,
    ScalingSine,
    TruthFrame,
    TruthVehicle,
    decode,
    encode,
)
from swarm.net import keys

__all__ = ["MUTATIONS", "mutate", "random_payload", "example_messages", "fleet_layout", "spray_garbage"]

# Number texts that are valid JSON but not representable, or out of every field's range.
HUGE_NUMBERS = (
    "1e309", "-1e400", "1e-400", "18446744073709551616", "9223372036854775808",
    "-9223372036854775809", "123456789012345678901234567890.5", "1" * 400,
)
NON_JSON_NUMBERS = ("NaN", "Infinity", "-Infinity", "nan", "+1", "01", "1.", ".5", "0x10")
_PLACEHOLDER = "\u0000@@raw@@\u0000"


def example_messages(fleet: str = "f", agent_id: int = 1) -> dict[type, Any]:
    """One valid message of every wire type (the seeds of the mutations)."""
    edge = ConfigEdge(edge=1, tail=agent_id, head=agent_id + 1, d_star_m=15.0,
                      mu=MuComponents(rotation=-1.0))
    return {
        AgentState: AgentState(
            agent_id=agent_id, seq=3, stamp_ns=1_700_000_000_000_000_000, lat_deg=52.1,
            lon_deg=6.5, alt_m=12.0, velocity_ned_m_s=[1.0, 0.0, 0.0], yaw_rad=0.3,
            position_local_ned_m=[0.0, 1.0, -10.0],
        ),
        ControlReport: ControlReport(
            agent_id=agent_id, seq=1, stamp_ns=11, t_s=0.5, config_id=2,
            own_state=NeighbourInput(agent_id=agent_id, seq=3, stamp_ns=10),
            neighbours=[NeighbourInput(agent_id=agent_id + 1, seq=4, stamp_ns=9)],
            edges=[EdgeReport(edge=1, neighbour=agent_id + 1, role="tail", z_body_m=[15.0, 0.0],
                              measured_m=15.0, desired_m=15.0, error_m=0.0, mu=-1.0)],
            command_body_m_s=[0.0, -1.0, 0.0],
            timing=LoopTiming(period_s=0.02, jitter_s=0.0, compute_s=0.001, data_age_s=0.004),
        ),
        AgentStatus: AgentStatus(agent_id=agent_id, stamp_ns=1, state="running",
                                 dropped={"AgentState": 2}, config_id=2),
        PauseWish: PauseWish(agent_id=agent_id, seq=3, stamp_ns=5, t0_ns=1, wishing=True,
                             cause="ground hold", since_ns=4, mission_ns=3, anchor_ns=1, paused=True),
        AgentConfig: AgentConfig(fleet=fleet, agent_id=agent_id, config_id=2, dims=2,
                                 edges=[edge], gain=5.0,
                                 scaling=ScalingSine(amplitude=0.26667, omega=1.5)),
        ConfigAck: ConfigAck(agent_id=agent_id, config_id=2, ok=False, reason="edge 3?"),
        FleetCommand: FleetCommand(cmd_id="c1", kind="start", issued_ns=5, t0_ns=6, targets=[1]),
        CommandAck: CommandAck(cmd_id="c1", agent_id=agent_id, kind="start", ok=True),
        DesignRecord: DesignRecord(
            fleet=fleet, scenario="s", stamp_ns=1, dims=2, positions=[[0.0, 0.0], [15.0, 0.0]],
            gain=5.0, velocity=[0.0, 0.0], angular_velocity=0.1, scaling=ScalingSine(
                amplitude=0.2, omega=1.0),
            edges=[DesignEdge(id=1, tail=1, head=2, distance=15.0, mu=MuComponents(),
                              mu_tilde=MuComponents())],
            rigidity={"rank": 3, "eigenvalues": [0.0, 1.5]},
        ),
        TruthFrame: TruthFrame(stamp_ns=1, t=None, vehicles=[
            TruthVehicle(id=1, position=[0.0, 0.0, -10.0], velocity=[0.0, 0.0, 0.0], yaw=0.0)]),
        ClockSample: ClockSample(stamp_ns=1, step=0, period_ns=20_000_000, members=[1]),
        FleetEvent: FleetEvent(stamp_ns=2, t_s=8.0, kind="fault", process=f"agent{agent_id}",
                               agent=agent_id, action="kill", detail="faults[0]"),
        LockstepGate: LockstepGate(op="release", gate_ns=5, leave=[agent_id], join=[], mute=[agent_id]),
        LockstepGateReply: LockstepGateReply(ok=False, sim_ns=3, reason="gate past"),
    }


# --- mutations ----------------------------------------------------------------------------


def _paths(node: Any, path: tuple = ()) -> list[tuple]:
    """Every path (tuple of keys/indices) to a node of a decoded JSON tree, root first."""
    out = [path]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, path + (i,))
    return out


def _replace(tree: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    parent = tree
    for k in path[:-1]:
        parent = parent[k]
    parent[path[-1]] = value
    return tree


def _dump(tree: Any, raw: str | None = None) -> bytes:
    text = json.dumps(tree, ensure_ascii=False)
    if raw is not None:
        text = text.replace(json.dumps(_PLACEHOLDER, ensure_ascii=False), raw)
    return text.encode("utf-8", "surrogatepass")


def _tree(payload: bytes) -> Any:
    try:
        return json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError):  # not JSON (any more): start over
        return {"v": 1}


def _pick(rng: random.Random, tree: Any, leaves_only: bool = False) -> tuple:
    paths = _paths(tree)
    if leaves_only:
        paths = [p for p in paths if not isinstance(_get(tree, p), dict | list)] or paths
    return rng.choice(paths)


def _get(tree: Any, path: tuple) -> Any:
    for k in path:
        tree = tree[k]
    return tree


def bit_flip(payload: bytes, rng: random.Random) -> bytes:
    data = bytearray(payload or b"\0")
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(data))
        data[i] ^= 1 << rng.randrange(8)
    return bytes(data)


def truncate(payload: bytes, rng: random.Random) -> bytes:
    return payload[: rng.randrange(len(payload))] if payload else b""


def type_swap(payload: bytes, rng: random.Random) -> bytes:
    tree = _tree(payload)
    others = ["x", "", 0, -1, 1.5, True, False, None, [], {}, [1, 2], {"a": 1}, "1e3", "a" * 1000]
    return _dump(_replace(tree, _pick(rng, tree), rng.choice(others)))


def huge_number(payload: bytes, rng: random.Random) -> bytes:
    tree = _tree(payload)
    path = _pick(rng, tree, leaves_only=True)
    return _dump(_replace(tree, path, _PLACEHOLDER), rng.choice(HUGE_NUMBERS))


def nan_as_null(payload: bytes, rng: random.Random) -> bytes:
    """A number replaced by null (what msgspec writes for NaN) or by a non-JSON literal."""
    tree = _tree(payload)
    numbers = [p for p in _paths(tree) if isinstance(_get(tree, p), int | float)
               and not isinstance(_get(tree, p), bool)] or [_pick(rng, tree)]
    path = rng.choice(numbers)
    if rng.random() < 0.5:
        return _dump(_replace(tree, path, None))
    return _dump(_replace(tree, path, _PLACEHOLDER), rng.choice(NON_JSON_NUMBERS))


def unknown_key(payload: bytes, rng: random.Random) -> bytes:
    tree = _tree(payload)
    dicts = [p for p in _paths(tree) if isinstance(_get(tree, p), dict)]
    if not dicts:
        return _dump({"unexpected": tree})
    node = _get(tree, rng.choice(dicts))
    node[rng.choice(["unexpected", "__proto__", "V", "agent_id ", "", "\u00e9"])] = rng.choice([1, "x", None])
    return _dump(tree)


def drop_key(payload: bytes, rng: random.Random) -> bytes:
    tree = _tree(payload)
    dicts = [p for p in _paths(tree) if isinstance(_get(tree, p), dict) and _get(tree, p)]
    if not dicts:
        return b"{}"
    node = _get(tree, rng.choice(dicts))
    node.pop(rng.choice(list(node)))
    return _dump(tree)


def wrong_version(payload: bytes, rng: random.Random) -> bytes:
    tree = _tree(payload)
    if not isinstance(tree, dict):
        tree = {}
    tree["v"] = rng.choice([0, 2, -1, 10**6, "1", 1.0, None])
    return _dump(tree)


def unknown_tag(payload: bytes, rng: random.Random) -> bytes:
    tree = _tree(payload)
    tagged = [p for p in _paths(tree) if p and p[-1] in ("kind", "role", "state", "frame", "dims")]
    if not tagged:
        return type_swap(payload, rng)
    return _dump(_replace(tree, rng.choice(tagged), rng.choice(["", "KIND", "exponential", 4, None])))


def deep_nesting(payload: bytes, rng: random.Random) -> bytes:
    tree = _tree(payload)
    depth = rng.choice([64, 1000, 5000, 100_000])
    opener, closer = rng.choice([("[", "]"), ('{"a":', "}")])
    raw = opener * depth + "1" + closer * depth
    return _dump(_replace(tree, _pick(rng, tree), _PLACEHOLDER), raw)


def bad_text(payload: bytes, rng: random.Random) -> bytes:
    """Invalid UTF-8, lone surrogate escapes, raw control characters inside strings."""
    tree = _tree(payload)
    strings = [p for p in _paths(tree) if isinstance(_get(tree, p), str)]
    if strings and rng.random() < 0.5:
        raw = rng.choice(['"\\ud800"', '"\\udfff\\ud800"', '"a\u0001b"', '"\\u00"', '"\\x41"'])
        return _dump(_replace(tree, rng.choice(strings), _PLACEHOLDER), raw)
    data = bytearray(payload or b'""')
    data.insert(rng.randrange(len(data) + 1), rng.choice([0xFF, 0xC0, 0x80, 0xED, 0xF8]))
    return bytes(data)


def duplicate_key(payload: bytes, rng: random.Random) -> bytes:
    text = payload.decode("utf-8", "replace")
    if not text.startswith("{") or len(text) < 3:
        return payload + payload
    key = rng.choice(['"v":2', '"v":1', '"agent_id":0', '"agent_id":"x"'])
    return (text[:1] + key + "," + text[1:]).encode() if rng.random() < 0.5 else (
        text[:-1] + "," + key + "}").encode()


def framing(payload: bytes, rng: random.Random) -> bytes:
    """Whitespace/BOM around, trailing bytes, two messages glued, or wrapped in an array."""
    choice = rng.randrange(5)
    if choice == 0:
        return b"\xef\xbb\xbf" + payload
    if choice == 1:
        return payload + rng.choice([b"x", b"}", b"\0", b" 1"])
    if choice == 2:
        return payload + payload
    if choice == 3:
        return b"[" + payload + b"]"
    return b" \t\r\n" + payload + b"\n"


MUTATIONS: tuple[Callable[[bytes, random.Random], bytes], ...] = (
    bit_flip, truncate, type_swap, huge_number, nan_as_null, unknown_key, drop_key,
    wrong_version, unknown_tag, deep_nesting, bad_text, duplicate_key, framing,
)


def mutate(payload: bytes, rng: random.Random, rounds: int = 1) -> bytes:
    """Apply `rounds` random mutations in a row."""
    for _ in range(rounds):
        payload = rng.choice(MUTATIONS)(payload, rng)
    return payload


def random_payload(rng: random.Random) -> bytes:
    """Unstructured garbage: random bytes, random JSON, or empty."""
    kind = rng.randrange(4)
    if kind == 0:
        return rng.randbytes(rng.randrange(0, 200))
    if kind == 1:
        return b""
    if kind == 2:
        return rng.choice([b"null", b"[]", b"{}", b"0", b'"x"', b"true", b"1e999", b"{" * 50])
    value = rng.choice([{"a": [1, 2, {"b": None}]}, [1.5, "x"], {"v": 1}, "s" * 300, -7])
    return json.dumps(value).encode()


# --- the fleet's key layout ------------------------------------------------------------------


def fleet_layout(fleet: str, agent_ids: Iterable[int]) -> dict[str, type]:
    """Every published key of the fleet (keys.py) -> the message type it carries."""
    layout: dict[str, type] = {
        keys.fleet_cmd(fleet): FleetCommand,
        keys.ground_design(fleet): DesignRecord,
        keys.plant_truth(fleet): TruthFrame,
    }
    for i in agent_ids:
        layout[keys.agent_state(fleet, i)] = AgentState
        layout[keys.agent_control(fleet, i)] = ControlReport
        layout[keys.agent_status(fleet, i)] = AgentStatus
        layout[keys.agent_ack(fleet, i)] = CommandAck
        layout[keys.agent_config_active(fleet, i)] = AgentConfig
        layout[keys.agent_pause(fleet, i)] = PauseWish
    return layout


# Zenoh drops puts on congestion by default; the spray must arrive (big deep-nesting payloads
# are fragmented) so that receivers can be checked for counting every one.
_RELIABLE = {"congestion_control": zenoh.CongestionControl.BLOCK}


def _is_garbage(payload: bytes, kind: type) -> bool:
    try:
        decode(payload, kind)
    except WireError:
        return True
    return False


def _garbage_for(kind: type, seed_payload: bytes, rng: random.Random) -> bytes:
    while True:
        if rng.random() < 0.2:
            payload = random_payload(rng)
        else:
            payload = mutate(seed_payload, rng, rounds=rng.choice([1, 1, 2, 3]))
        if _is_garbage(payload, kind):
            return payload


def spray_garbage(
    session: Any,
    fleet: str,
    agent_ids: Iterable[int],
    rounds: int,
    *,
    seed: int = 0,
    config_queries: bool = True,
) -> dict[str, int]:
    """Put `rounds` garbage payloads on every key of the fleet layout; returns {key: count sent}.

    Each payload is random or a mutation of a valid message of the key's type, and always one
    that messages.decode refuses for that type. With `config_queries`, also sends `rounds`
    garbage uploads (queries) to every agent's config key (counted under that key); their
    replies are not awaited (the function never blocks on the fleet).
    """
    ids = list(agent_ids)
    rng = random.Random(seed)
    layout = fleet_layout(fleet, ids)
    seeds = {i: example_messages(fleet, i) for i in ids}
    default_seeds = example_messages(fleet, ids[0] if ids else 1)
    sent = {key: 0 for key in layout}
    lock = threading.Lock()
    replies: list[Any] = []

    def on_reply(reply: Any) -> None:
        with lock:
            replies.append(reply)

    for _ in range(rounds):
        for key, kind in layout.items():
            agent = keys.parse_agent_id(key)
            seed_msg = (seeds[agent] if agent is not None else default_seeds)[kind]
            session.put(key, _garbage_for(kind, encode(seed_msg), rng), **_RELIABLE)
            sent[key] += 1
        if config_queries:
            for i in ids:
                key = keys.agent_config(fleet, i)
                payload = _garbage_for(AgentConfig, encode(seeds[i][AgentConfig]), rng)
                session.get(key, on_reply, payload=payload, timeout=2.0, **_RELIABLE)
                sent[key] = sent.get(key, 0) + 1
    return sent
