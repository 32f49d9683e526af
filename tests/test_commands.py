"""The `swarm` subcommand table and the front-ends moved into swarm/commands/ (fast)."""

from __future__ import annotations

import importlib
import stat

import pytest

from swarm.commands.cli import SUBCOMMANDS
from swarm.commands.security import main as security_main


@pytest.mark.parametrize("name", sorted(n for n, (mod, _, _) in SUBCOMMANDS.items() if not mod.startswith("bench.")))
def test_every_subcommand_lives_in_the_commands_room(name):
    module_name, func_name, _ = SUBCOMMANDS[name]
    assert module_name.startswith("swarm.commands."), (name, module_name)
    assert callable(getattr(importlib.import_module(module_name), func_name))


def test_swarm_security_writes_zenoh_configs_and_mavlink_keys(tmp_path, capsys):
    assert security_main(["zenoh", str(tmp_path / "z"), "--fleet", "f", "--agents", "2"]) == 0
    names = {line.split()[0] for line in capsys.readouterr().out.splitlines()}
    assert {"router", "ground", "agent1", "agent2", "plant", "recorder", "launcher"} <= names
    assert (tmp_path / "z" / "agent2.json5").exists()
    assert security_main(["mavlink", str(tmp_path / "k"), "--vehicles", "3"]) == 0
    keys = sorted((tmp_path / "k").iterdir())
    assert [k.name for k in keys] == ["vehicle_1.key", "vehicle_2.key", "vehicle_3.key"]
    assert all(k.stat().st_size == 32 and stat.S_IMODE(k.stat().st_mode) == 0o600 for k in keys)


def test_swarm_security_names_a_bad_fleet(tmp_path):
    from swarm.errors import SwarmError

    with pytest.raises(SwarmError, match="bad fleet"):
        security_main(["zenoh", str(tmp_path), "--fleet", "bad fleet", "--agents", "1"])
