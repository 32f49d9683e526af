"""The rooms of the library, as the README's map draws them, checked on the source itself.

Every rule here reads the import statements (top level and inside functions) with `ast`, so a
change that breaks the map fails here, naming the file, the line and the import.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Level of each room: a room may import the rooms strictly below it, and itself.
ROOM_LEVEL = {
    "swarm": 0,  # the ground floor: messages, geo, clock, errors, process
    "swarm.formation": 1,
    "swarm.mavlink": 2,
    "swarm.net": 2,
    "swarm.recording": 3,
    "swarm.commands": 4,
}
EXECUTABLES = ("agent_proc", "ground_station", "sitl_plant")
# formation/ is pure: no I/O, no threads, no clocks.
FORMATION_FORBIDDEN = (
    "zenoh", "pymavlink", "mcap", "socket", "select", "threading", "subprocess", "time",
    "asyncio", "swarm.clock", "swarm.process",
)
MAX_PRODUCT_LINES = 620


def _product_files() -> list[Path]:
    files: list[Path] = []
    for top in ("swarm", *EXECUTABLES, "bench"):
        files.extend(sorted((REPO / top).rglob("*.py")))
    return files


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _room_of(module: str) -> str | None:
    if not (module == "swarm" or module.startswith("swarm.")):
        return None
    parts = module.split(".")
    if len(parts) >= 2 and f"swarm.{parts[1]}" in ROOM_LEVEL:
        return f"swarm.{parts[1]}"
    return "swarm"


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) for every import in the file; `from a import b` yields a.b too."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            found.extend((node.lineno, f"{node.module}.{alias.name}") for alias in node.names)
    return found


def _rel(path: Path) -> str:
    return str(path.relative_to(REPO))


def test_each_room_imports_only_rooms_below_it():
    bad = []
    for path in _product_files():
        module = _module_of(path)
        if module.endswith("__main__") and module.count(".") == 1 and module.startswith("swarm"):
            continue  # `python -m swarm` is the top of the house: it starts the commands room
        room = _room_of(module)
        for line, imported in _imports(path):
            target = _room_of(imported)
            if target is None:
                continue
            # `from swarm import geo` names the ground floor's module, not the package.
            if imported.count(".") == 1 and imported.split(".")[1] in ("formation", "net", "mavlink", "recording", "commands"):
                target = imported
            if room is not None:
                if target == room:
                    continue
                if ROOM_LEVEL[target] >= ROOM_LEVEL[room]:
                    bad.append(f"{_rel(path)}:{line}: room {room} imports {imported} (room {target})")
            elif module.split(".")[0] in EXECUTABLES and target == "swarm.commands":
                bad.append(f"{_rel(path)}:{line}: an executable imports the commands room ({imported})")
    assert not bad, "\n".join(bad)


def test_formation_is_pure():
    bad = []
    for path in sorted((REPO / "swarm" / "formation").rglob("*.py")):
        for line, imported in _imports(path):
            if any(imported == f or imported.startswith(f + ".") for f in FORMATION_FORBIDDEN):
                bad.append(f"{_rel(path)}:{line}: formation imports {imported}")
    assert not bad, "\n".join(bad)


def test_executables_never_import_each_other():
    bad = []
    for exe in EXECUTABLES:
        for path in sorted((REPO / exe).rglob("*.py")):
            for line, imported in _imports(path):
                other = imported.split(".")[0]
                if other in EXECUTABLES and other != exe:
                    bad.append(f"{_rel(path)}:{line}: {exe} imports {imported}")
    assert not bad, "\n".join(bad)


def test_nothing_outside_tests_imports_tests():
    bad = [
        f"{_rel(path)}:{line}: imports {imported}"
        for path in _product_files()
        for line, imported in _imports(path)
        if imported.split(".")[0] in ("tests", "conftest", "harness", "support")
    ]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    ("library", "rooms"),
    [
        ("zenoh", ("swarm.net",)),
        ("mcap", ("swarm.recording",)),
    ],
)
def test_third_party_transports_stay_in_their_room(library, rooms):
    """zenoh only in net/ and mcap only in recording/; the few modules that need a library's own
    types are listed here, each with its reason."""
    allowed_outside = {
        # modules that need zenoh's own types (e.g. a Sample in a callback signature)
        "zenoh": set(),
        "mcap": set(),
    }[library]
    bad = []
    for path in _product_files():
        module = _module_of(path)
        if _room_of(module) in rooms or module in allowed_outside:
            continue
        for line, imported in _imports(path):
            if imported == library or imported.startswith(library + "."):
                bad.append(f"{_rel(path)}:{line}: {module} imports {library}")
    assert not bad, "\n".join(bad)


def test_no_sys_path_edits_outside_tests():
    bad = []
    for path in _product_files():
        for lineno, text in enumerate(path.read_text().splitlines(), 1):
            if "sys.path.insert" in text or "sys.path.append" in text:
                bad.append(f"{_rel(path)}:{lineno}: {text.strip()}")
    assert not bad, "\n".join(bad)


def test_process_groups_are_signalled_in_one_module():
    users = sorted(
        _rel(path)
        for top in ("swarm", *EXECUTABLES, "bench", "tests")
        for path in (REPO / top).rglob("*.py")
        if "killpg" in path.read_text() and path.name != "test_layout.py"
    )
    assert users == ["swarm/process.py"], users


def test_no_product_file_is_over_the_limit():
    big = [
        f"{_rel(path)}: {n} lines"
        for path in _product_files()
        if (n := len(path.read_text().splitlines())) > MAX_PRODUCT_LINES
    ]
    assert not big, "\n".join(big)


def test_key_expressions_are_built_in_the_keys_module():
    """No module but swarm/net/keys.py writes a 'swarm/...' key by string formatting."""
    bad = []
    for path in _product_files():
        if _rel(path) == "swarm/net/keys.py":
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.JoinedStr):
                head = node.values[0] if node.values else None
                if isinstance(head, ast.Constant) and str(head.value).startswith("swarm/"):
                    bad.append(f"{_rel(path)}:{node.lineno}: f-string key expression")
    assert not bad, "\n".join(bad)
