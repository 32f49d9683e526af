"""Property-based fuzzing of every wire decoder (hypothesis).

For every type in messages.MESSAGE_TYPES:
- generated valid messages round-trip: encode(decode(encode(m))) == encode(m);
- random bytes, random JSON and mutations of valid encodings (tests/garbage.py) either decode
  into a valid typed message (which re-encodes and round-trips) or raise WireError: never
  another exception;
and the Zenoh receivers (LatestCache, Inbox, CommandListener, serve_config) count and drop a
mutation spray over the whole key layout, then still take valid messages.
"""

from __future__ import annotations

import math
import random
import time

import msgspec
import msgspec.inspect as mi
import pytest
from garbage import MUTATIONS, example_messages, fleet_layout, mutate, random_payload, spray_garbage
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import wait_for

from swarm import messages
from swarm.errors import WireError
from swarm.net import keys, transport

TYPES = sorted(messages.MESSAGE_TYPES.items())
INT64 = (-(2**63), 2**63 - 1)
FUZZ = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None
)

# --- strategies from the msgspec type information --------------------------------------------


def _json_any(depth: int = 2) -> st.SearchStrategy:
    leaves = st.one_of(
        st.none(), st.booleans(), st.integers(*INT64), st.text(max_size=8),
        st.floats(allow_nan=False, allow_infinity=False),
    )
    return st.recursive(
        leaves,
        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
        max_leaves=6,
    )


def _bounds(t, lo_default, hi_default):
    lo, hi = lo_default, hi_default
    lo_open = hi_open = False
    if t.ge is not None:
        lo = t.ge
    if t.gt is not None:
        lo, lo_open = t.gt, True
    if t.le is not None:
        hi = t.le
    if t.lt is not None:
        hi, hi_open = t.lt, True
    return lo, hi, lo_open, hi_open


def strategy(t: mi.Type) -> st.SearchStrategy:
    """A hypothesis strategy for values of a msgspec type (only what the messages use)."""
    if isinstance(t, mi.IntType):
        lo, hi, lo_open, hi_open = _bounds(t, *INT64)
        return st.integers(lo + lo_open, hi - hi_open)
    if isinstance(t, mi.FloatType):
        lo, hi, lo_open, hi_open = _bounds(t, None, None)
        return st.floats(lo, hi, exclude_min=lo_open and lo is not None,
                         exclude_max=hi_open and hi is not None, allow_nan=False, allow_infinity=False)
    if isinstance(t, mi.StrType):
        return st.text(max_size=12)
    if isinstance(t, mi.BoolType):
        return st.booleans()
    if isinstance(t, mi.NoneType):
        return st.none()
    if isinstance(t, mi.LiteralType):
        return st.sampled_from(t.values)
    if isinstance(t, mi.ListType):
        return st.lists(strategy(t.item_type), max_size=3)
    if isinstance(t, mi.DictType):
        return st.dictionaries(strategy(t.key_type), strategy(t.value_type), max_size=3)
    if isinstance(t, mi.AnyType):
        return _json_any()
    if isinstance(t, mi.UnionType):
        return st.one_of(*(strategy(x) for x in t.types))
    if isinstance(t, mi.StructType):
        required, optional = {}, {}
        for f in t.fields:
            s = st.just(messages.SCHEMA_VERSION) if f.name == "v" else strategy(f.type)
            (required if f.required else optional)[f.name] = s
        return st.fixed_dictionaries(required, optional=optional).map(lambda kw: t.cls(**kw))
    raise TypeError(f"no strategy for msgspec type {t!r}: extend tests/test_fuzz_wire.py")


VALID = {name: strategy(mi.type_info(kind)) for name, kind in TYPES}


def _payloads(kind: type) -> st.SearchStrategy:
    """Garbage for one type: random bytes/JSON, or mutations of generated valid messages."""
    name = kind.__name__
    return st.one_of(
        st.binary(max_size=300),
        st.randoms(use_true_random=False).map(random_payload),
        st.tuples(VALID[name], st.randoms(use_true_random=False), st.integers(1, 4)).map(
            lambda a: mutate(messages.encode(a[0]), a[1], rounds=a[2])
        ),
        st.tuples(st.sampled_from(MUTATIONS), st.randoms(use_true_random=False)).map(
            lambda a: a[0](messages.encode(example_messages()[kind]), a[1])
        ),
    )


def _assert_valid(msg, kind: type) -> None:
    """A decoded message is a fully valid value: its type, finite, re-encodable, round-trips."""
    assert type(msg) is kind
    builtins = msgspec.to_builtins(msg)

    def finite(x):
        if isinstance(x, float):
            assert math.isfinite(x)
        elif isinstance(x, dict):
            for v in x.values():
                finite(v)
        elif isinstance(x, list):
            for v in x:
                finite(v)

    finite(builtins)
    data = messages.encode(msg)
    assert messages.decode(data, kind) == msg
    assert messages.encode(messages.decode(data, kind)) == data


# --- properties --------------------------------------------------------------------------------


@pytest.mark.parametrize("name,kind", TYPES, ids=[n for n, _ in TYPES])
def test_generated_messages_round_trip(name, kind):
    @FUZZ
    @given(VALID[name])
    def check(msg):
        data = messages.encode(msg)
        again = messages.decode(data, kind)
        assert again == msg
        assert messages.encode(again) == data

    check()


@pytest.mark.parametrize("name,kind", TYPES, ids=[n for n, _ in TYPES])
def test_decode_returns_a_valid_message_or_raises_wire_error(name, kind):
    @settings(FUZZ, max_examples=150)
    @given(_payloads(kind))
    def check(payload):
        try:
            msg = messages.decode(payload, kind)
        except WireError as exc:
            assert kind.__name__ in str(exc)  # the error names the type (and field)
            return
        _assert_valid(msg, kind)

    check()


def test_the_seeds_cover_every_wire_type():
    assert set(example_messages()) == set(messages.MESSAGE_TYPES.values())


@pytest.mark.parametrize("mutation", MUTATIONS, ids=lambda m: m.__name__)
def test_every_mutation_of_every_type_is_handled(mutation):
    """Each mutation kind, 40 seeds, on each type's example: a valid message or WireError."""
    for kind, msg in example_messages().items():
        seed_payload = messages.encode(msg)
        for seed in range(40):
            payload = mutation(seed_payload, random.Random(seed))
            try:
                decoded = messages.decode(payload, kind)
            except WireError:
                continue
            _assert_valid(decoded, kind)


def test_deep_nesting_is_a_wire_error_everywhere():
    """Nesting far beyond Python's recursion limit, in every position, including Any fields."""
    deep = "[" * 200_000 + "]" * 200_000
    for kind, msg in example_messages().items():
        text = messages.encode(msg).decode()
        candidates = [deep, text[:-1] + f',"x":{deep}}}']
        if kind is messages.DesignRecord:  # rigidity is dict[str, Any]: no schema to stop early
            candidates.append(text.replace('"rigidity":{', f'"rigidity":{{"deep":{deep},', 1))
        for payload in candidates:
            with pytest.raises(WireError):
                messages.decode(payload.encode(), kind)


def test_spray_sends_only_garbage_on_every_key():
    class Recorder:
        def __init__(self):
            self.puts, self.gets = [], []

        def put(self, key, payload, **_qos):
            self.puts.append((key, payload))

        def get(self, key, handler, payload, timeout, **_qos):
            self.gets.append((key, payload))

    fake = Recorder()
    sent = spray_garbage(fake, "f", [1, 2], rounds=30, seed=3)
    layout = fleet_layout("f", [1, 2])
    assert {k: v for k, v in sent.items() if k in layout} == {k: 30 for k in layout}
    assert sent[keys.agent_config("f", 1)] == sent[keys.agent_config("f", 2)] == 30
    for key, payload in fake.puts:
        with pytest.raises(WireError):
            messages.decode(payload, layout[key])
    for _key, payload in fake.gets:
        with pytest.raises(WireError):
            messages.decode(payload, messages.AgentConfig)
    assert len({p for _k, p in fake.puts}) > 0.7 * len(fake.puts)  # not the same few payloads


# --- the receivers on a real Zenoh session ------------------------------------------------------


@pytest.mark.slow
def test_receivers_count_and_drop_a_mutation_spray(fleet):
    ids = [1, 2]
    with transport.open_session() as rx, transport.open_session() as tx:
        states_c, status_c, acks_c, cmd_c, design_c, truth_c, config_c = (
            transport.DropCounter() for _ in range(7)
        )
        states = transport.LatestCache(rx, keys.all_agent_states(fleet), messages.AgentState, states_c)
        status = transport.LatestCache(rx, keys.all_agent_status(fleet), messages.AgentStatus, status_c)
        acks = transport.Inbox(rx, keys.all_agent_acks(fleet), messages.CommandAck, acks_c)
        commands = transport.CommandListener(rx, fleet, 1, cmd_c)
        design = transport.Inbox(rx, keys.ground_design(fleet), messages.DesignRecord, design_c)
        truth = transport.Inbox(rx, keys.plant_truth(fleet), messages.TruthFrame, truth_c)
        refused: list[str] = []

        def handler(payload: bytes) -> messages.ConfigAck:
            try:
                cfg = messages.decode(payload, messages.AgentConfig)
            except WireError as exc:
                config_c.count("AgentConfig", str(exc))
                refused.append(str(exc))
                return messages.ConfigAck(agent_id=1, config_id=None, ok=False, reason=str(exc))
            return messages.ConfigAck(agent_id=1, config_id=cfg.config_id, ok=True)

        queryable = transport.serve_config(rx, fleet, 1, handler)
        # The two peers must have found each other before the spray starts.
        first = example_messages(fleet, 1)[messages.AgentState]
        wait_for(
            lambda: tx.put(keys.agent_state(fleet, 1), messages.encode(first)) or states.poll().get(1),
            20, "the sending session connected", poll_s=0.1,
        )
        states.forget(1)
        total: dict[str, int] = {}
        for round_no in range(25):  # small bursts: the state/status rings hold 64 samples
            for key, n in spray_garbage(tx, fleet, ids, rounds=1, seed=round_no).items():
                total[key] = total.get(key, 0) + n
            states.poll()
            status.poll()
        per_agent = len(ids) * 25
        expected = {
            states_c: per_agent, status_c: per_agent, acks_c: per_agent, cmd_c: 25,
            design_c: 25, truth_c: 25, config_c: 25,
        }
        assert total[keys.fleet_cmd(fleet)] == 25 and total[keys.agent_config(fleet, 1)] == 25

        def counted():
            # Every receiver counts what it decodes when its reader drains it (no callback
            # threads): caches on poll(), inboxes and the command listener on drain().
            states.poll()
            status.poll()
            commands.drain()
            for inbox in (acks, design, truth):
                inbox.drain()
            return all(c.total >= n for c, n in expected.items())

        try:
            wait_for(counted, 30, "every garbage payload counted")
        except AssertionError:
            raise AssertionError(f"counted {[c.counts for c in expected]}, expected {list(expected.values())}") from None
        # Valid messages still flow after the spray.
        good = example_messages(fleet, 2)
        state = msgspec.structs.replace(good[messages.AgentState], stamp_ns=time.time_ns())
        tx.put(keys.agent_state(fleet, 2), messages.encode(state))
        cmd = messages.FleetCommand(cmd_id="after-spray", kind="hold", issued_ns=1)
        tx.put(keys.fleet_cmd(fleet), messages.encode(cmd))
        wait_for(lambda: states.poll().get(2, (None,))[0] == state, 10, "a valid state after the spray")
        got = wait_for(commands.drain, 10, "a valid command after the spray")
        assert [c.cmd_id for c in got] == ["after-spray"]
        ack = transport.upload_config(tx, fleet, example_messages(fleet, 1)[messages.AgentConfig])
        assert ack.ok
        time.sleep(0.2)
        states.poll()
        status.poll()
        assert {c: c.total for c in expected} == expected  # exactly once each, nothing else
        states_now = set(states.poll())  # 1 may be back: a late copy of the connection probe
        assert 2 in states_now and states_now <= {1, 2} and status.poll() == {}
        assert acks.drain() == [] and design.drain() == [] and truth.drain() == []
        assert len(refused) == 25
        queryable.undeclare()
