"""Configuration upload to a real agent process (issue 3's acceptance): a wrong field type is
refused with a reason naming the field, and the agent keeps its previous configuration."""

from __future__ import annotations

import json

import msgspec
import pytest
from harness import FleetHarness
from support import REPO, wait_for

from swarm.messages import AgentConfig, decode, encode
from swarm.net import keys, transport

pytestmark = pytest.mark.slow


def test_bad_upload_is_refused_naming_the_field_and_the_old_config_stays(procs):
    with FleetHarness(procs, scenario=REPO / "scenarios" / "paper_square.toml") as h:
        h.start_plant()
        h.start_agents([1])
        h.wait_state("waiting_config", ids=[1], timeout_s=60)
        active: list[AgentConfig] = []
        sub = h.session.declare_subscriber(
            keys.agent_config_active(h.fleet, 1),
            lambda s: active.append(decode(s.payload.to_bytes(), AgentConfig)),
        )
        good = h.configs[1]
        ack = transport.upload_config(h.session, h.fleet, good)
        assert ack.ok and ack.config_id == good.config_id
        wait_for(lambda: active, 10, "the accepted configuration to be published")

        bad = json.loads(encode(msgspec.structs.replace(good, config_id=good.config_id + 1)))
        bad["edges"][0]["d_star_m"] = "fifteen"
        ack = transport.request_config_bytes(h.session, h.fleet, 1, json.dumps(bad).encode())
        assert not ack.ok
        assert "d_star_m" in ack.reason and "edges[0]" in ack.reason, ack.reason

        status = wait_for(lambda: h.status(1), 10, "a status from agent 1")
        assert status.config_id == good.config_id
        assert h.status(1).state == "configured"
        assert [c.config_id for c in active] == [good.config_id]
        sub.undeclare()
