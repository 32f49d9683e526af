"""Network namespaces for multi-host tests: one namespace per service, like one host each.

Layout (everything lives in namespaces this module creates; the root namespace is not touched):

    <tag>_hub        a Linux bridge br0 and one port p-<service> per service (the "switch")
    <tag>_<service>  lo + eth0 (the peer of p-<service>) with 10.77.0.<n>/24, no default route
    serial links     optional point-to-point veths between two service namespaces (e.g. a
                     companion computer's serial line to its autopilot): 10.78.<k>.1/30 <-> .2/30

Names resolve per namespace through /etc/netns/<namespace>/hosts, which `ip netns exec`
bind-mounts over /etc/hosts, so commands keep docker-compose's host names (router, plant,
agent{id}). `Topology.cut(service)` takes the service's switch port down (a pulled cable);
`restore(service)` brings it back.

Namespace names are `swn<pid>_<hex>_<service>`: unique per run, and a later run removes those of
a test process that no longer exists (`sweep_stale`).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import uuid
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "NET",
    "SERIAL_NET",
    "unavailable_reason",
    "sweep_stale",
    "Host",
    "SerialLink",
    "Topology",
    "process_netns_inode",
]

NET = "10.77.0"  # the switched test network, /24
SERIAL_NET = "10.78"  # serial links: 10.78.<k>.0/30
_PREFIX = "swn"
_NAME_RE = re.compile(rf"^{_PREFIX}(\d+)_[0-9a-f]+_")
_NETNS_DIR = Path("/var/run/netns")
_ETC_NETNS = Path("/etc/netns")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")
    return proc


def unavailable_reason() -> str:
    """Why namespaces cannot be used here ("" if they can): not root, or no working `ip netns`."""
    if os.geteuid() != 0:
        return "network namespace tests need root"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    probe = f"{_PREFIX}{os.getpid()}_{uuid.uuid4().hex[:6]}_probe"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` does not work here: {made.stderr.strip()}"
    try:
        veth = _ip("-n", probe, "link", "add", "pa", "type", "veth", "peer", "name", "pb", check=False)
        if veth.returncode != 0:
            return f"cannot create veth pairs: {veth.stderr.strip()}"
        bridge = _ip("-n", probe, "link", "add", "br0", "type", "bridge", check=False)
        if bridge.returncode != 0:
            return f"cannot create a bridge: {bridge.stderr.strip()}"
    finally:
        _ip("netns", "del", probe, check=False)
    return ""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale() -> list[str]:
    """Delete namespaces (and hosts files) left by test processes that died without cleanup."""
    removed = []
    listing = _ip("netns", "list", check=False).stdout.split("\n")
    names = {line.split()[0] for line in listing if line.strip()}
    if _ETC_NETNS.is_dir():
        names |= {p.name for p in _ETC_NETNS.iterdir()}
    for name in sorted(names):
        match = _NAME_RE.match(name)
        if match is None or _pid_alive(int(match.group(1))):
            continue
        _ip("netns", "del", name, check=False)
        shutil.rmtree(_ETC_NETNS / name, ignore_errors=True)
        removed.append(name)
    return removed


@dataclass
class Host:
    """One service's namespace."""

    service: str
    netns: str
    address: str  # on eth0 (the switched network)
    hosts: dict[str, str] = field(default_factory=dict)  # name -> address, as this host sees them

    def wrap(self, argv: list[str]) -> list[str]:
        """argv run inside this namespace (`ip netns exec` execs it: same pid, same group)."""
        return ["ip", "netns", "exec", self.netns, *argv]


@dataclass(frozen=True)
class SerialLink:
    """A point-to-point veth between two services (a and b), outside the switch."""

    a: str
    b: str
    a_dev: str
    b_dev: str
    a_address: str
    b_address: str


class Topology:
    """Namespaces, the switch and the links of one test; a context manager that removes them."""

    def __init__(self, services: list[str]) -> None:
        if len(services) > 200:
            raise ValueError("at most 200 services on one /24")
        self.tag = f"{_PREFIX}{os.getpid()}_{uuid.uuid4().hex[:6]}"
        self.hub = f"{self.tag}_hub"
        self.hosts: dict[str, Host] = {}
        for n, service in enumerate(services, start=2):
            if not re.fullmatch(r"[a-z][a-z0-9]{0,9}", service):
                raise ValueError(f"service name {service!r}: lowercase letters and digits, <= 10")
            self.hosts[service] = Host(service, f"{self.tag}_{service}", f"{NET}.{n}")
        self.serial: list[SerialLink] = []
        self._made: list[str] = []

    def __enter__(self) -> Topology:
        sweep_stale()
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __getitem__(self, service: str) -> Host:
        return self.hosts[service]

    def _add_netns(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def _build(self) -> None:
        self._add_netns(self.hub)
        _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.hub, "link", "set", "br0", "up")
        for host in self.hosts.values():
            self._add_netns(host.netns)
            port = self.port(host.service)
            _ip("-n", self.hub, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", host.netns)
            _ip("-n", self.hub, "link", "set", port, "master", "br0", "up")
            _ip("-n", host.netns, "addr", "add", f"{host.address}/24", "dev", "eth0")
            _ip("-n", host.netns, "link", "set", "eth0", "up")
        for host in self.hosts.values():
            host.hosts = {other.service: other.address for other in self.hosts.values()}

    def port(self, service: str) -> str:
        """The switch port (hub side) of a service."""
        return f"p-{service}"

    def add_serial(self, a: str, b: str, a_dev: str, b_dev: str) -> SerialLink:
        """A point-to-point link a <-> b (10.78.<k>.1 on a, .2 on b), as a serial line would be."""
        k = len(self.serial) + 1
        ha, hb = self.hosts[a], self.hosts[b]
        _ip("-n", ha.netns, "link", "add", a_dev, "type", "veth", "peer", "name", b_dev, "netns", hb.netns)
        link = SerialLink(a, b, a_dev, b_dev, f"{SERIAL_NET}.{k}.1", f"{SERIAL_NET}.{k}.2")
        _ip("-n", ha.netns, "addr", "add", f"{link.a_address}/30", "dev", a_dev)
        _ip("-n", hb.netns, "addr", "add", f"{link.b_address}/30", "dev", b_dev)
        _ip("-n", ha.netns, "link", "set", a_dev, "up")
        _ip("-n", hb.netns, "link", "set", b_dev, "up")
        self.serial.append(link)
        return link

    def write_hosts(self) -> None:
        """/etc/netns/<namespace>/hosts for every host (from Host.hosts; edit those first)."""
        for host in self.hosts.values():
            directory = _ETC_NETNS / host.netns
            directory.mkdir(parents=True, exist_ok=True)
            lines = ["127.0.0.1 localhost"] + [f"{addr} {name}" for name, addr in sorted(host.hosts.items())]
            (directory / "hosts").write_text("\n".join(lines) + "\n")

    def cut(self, service: str) -> None:
        """Pull the service's cable at the switch (its eth0 loses carrier)."""
        _ip("-n", self.hub, "link", "set", self.port(service), "down")

    def restore(self, service: str) -> None:
        _ip("-n", self.hub, "link", "set", self.port(service), "up")

    def set_link(self, service: str, dev: str, up: bool) -> None:
        """Any device inside a service's namespace (e.g. one end of a serial link)."""
        _ip("-n", self.hosts[service].netns, "link", "set", dev, "up" if up else "down")

    def interfaces(self, service: str) -> list[str]:
        """Device names in a service's namespace (without the @peer suffix)."""
        out = _ip("-n", self.hosts[service].netns, "-o", "link", "show").stdout
        return sorted(line.split(":")[1].strip().split("@")[0] for line in out.splitlines() if line.strip())

    def packets(self, service: str, dev: str) -> tuple[int, int]:
        """(received, sent) packets of a device in a service's namespace, since it was created."""
        import json

        out = _ip("-n", self.hosts[service].netns, "-s", "-j", "link", "show", "dev", dev).stdout
        stats = json.loads(out)[0]["stats64"]
        return stats["rx"]["packets"], stats["tx"]["packets"]

    def routes(self, service: str) -> list[str]:
        out = _ip("-n", self.hosts[service].netns, "-4", "route", "show").stdout
        return [line.strip() for line in out.splitlines() if line.strip()]

    def netns_inode(self, service: str) -> int:
        return os.stat(_NETNS_DIR / self.hosts[service].netns).st_ino

    @staticmethod
    def tcp_peers(pid: int, local_port: int) -> set[str]:
        """Remote IPv4 addresses of established TCP connections to local_port in the network
        namespace of process pid (its /proc/<pid>/net/tcp: no `ip netns exec`, which sets up a
        mount namespace each time and is too heavy to poll during a run)."""
        peers = set()
        for line in Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]:
            fields = line.split()
            if len(fields) < 4 or fields[3] != "01":  # 01 = ESTABLISHED
                continue
            if int(fields[1].split(":")[1], 16) != local_port:
                continue
            remote = fields[2].split(":")[0]
            peers.add(".".join(str(b) for b in reversed(bytes.fromhex(remote))))
        return peers

    def close(self) -> None:
        """Remove every namespace and hosts file of this topology (idempotent)."""
        for name in reversed(self._made):
            _ip("netns", "del", name, check=False)
        self._made.clear()
        for host in self.hosts.values():
            shutil.rmtree(_ETC_NETNS / host.netns, ignore_errors=True)
        try:
            _ETC_NETNS.rmdir()  # only if empty: others may use it
        except OSError:
            pass


def process_netns_inode(pid: int) -> int:
    """The network namespace of a running process (compare with Topology.netns_inode)."""
    return os.stat(f"/proc/{pid}/ns/net").st_ino


def observe_main(argv: list[str]) -> int:
    """`python tests/netns.py observe FLEET OUT [zenoh args]`: one JSON line per agent control
    report and status received, appended to OUT (a watcher for tests, run inside a namespace).

    Lines: {"kind": "control"|"status", "agent", "stamp_ns", "recv_ns", "holding", "stale",
    "reason", "t_s" and "max_abs_error_m" (control) / "state" and "t0_ns" (status)}. Prints "ready" once subscribed;
    SIGTERM stops it (exit 0).
    """
    import argparse
    import json
    import signal
    import sys
    import threading
    import time

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import zenoh

    from swarm.errors import WireError
    from swarm.messages import AgentStatus, ControlReport, decode
    from swarm.net import keys, transport

    parser = argparse.ArgumentParser(prog="netns.py observe")
    parser.add_argument("fleet")
    parser.add_argument("out", type=Path)
    transport.add_zenoh_args(parser)
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with transport.open_session(transport.ZenohOptions.from_args(args)) as session, open(args.out, "a") as out:
        subs = [
            (ControlReport, session.declare_subscriber(keys.all_agent_controls(args.fleet), zenoh.handlers.RingChannel(4096))),
            (AgentStatus, session.declare_subscriber(keys.all_agent_status(args.fleet), zenoh.handlers.RingChannel(1024))),
        ]
        print("ready", flush=True)
        while not stop.is_set():
            for msg_type, sub in subs:
                while (sample := sub.try_recv()) is not None:
                    recv_ns = time.time_ns()
                    try:
                        msg = decode(sample.payload.to_bytes(), msg_type)
                    except WireError:
                        continue
                    row = {
                        "agent": msg.agent_id,
                        "stamp_ns": msg.stamp_ns,
                        "recv_ns": recv_ns,
                        "stale": list(msg.stale_neighbours),
                    }
                    if isinstance(msg, ControlReport):
                        errors = [abs(e.error_m) for e in msg.edges]
                        row.update(
                            kind="control",
                            t_s=msg.t_s,
                            holding=msg.holding,
                            reason=msg.hold_reason,
                            max_abs_error_m=max(errors) if errors else None,
                        )
                    else:
                        row.update(
                            kind="status",
                            holding=msg.state == "holding",
                            state=msg.state,
                            reason=msg.last_error,
                            t0_ns=msg.mission_t0_ns,
                        )
                    out.write(json.dumps(row) + "\n")
            out.flush()
            stop.wait(0.02)
        for _type, sub in subs:
            sub.undeclare()
    return 0


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] != ["observe"]:
        raise SystemExit("usage: python tests/netns.py observe FLEET OUT [zenoh args]")
    raise SystemExit(observe_main(sys.argv[2:]))
