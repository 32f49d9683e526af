"""Security material for a fleet: Zenoh credentials + access control, TLS.

Zenoh (`swarm run --secure`): one `swarm router` holds the access control list (ACL) and the
user/password dictionary; every process is a Zenoh *client* of that router with its own
identity, so the router knows who sent each message and filters by key expression:

    identity   may write (ingress at the router)                  may read
    ground     put swarm/<fleet>/cmd, swarm/<fleet>/ground/**;      swarm/<fleet>/**
               query swarm/<fleet>/agent/*/config
    agent<i>   put swarm/<fleet>/agent/<i>/** (state, control,      swarm/<fleet>/**
               status, ack, config/active); serve and reply to
               swarm/<fleet>/agent/<i>/config
    plant      put swarm/<fleet>/plant/**                           swarm/<fleet>/**
    recorder   nothing (its own liveliness token only)              swarm/<fleet>/**
    launcher   nothing (waits for liveliness tokens)                swarm/<fleet>/**

Each identity may also declare its own liveliness token swarm/<fleet>/alive/<role>/<id>
(agents only their own id). Everything else is denied (default_permission "deny"), including
every key outside swarm/<fleet>/ and the admin space. A client without credentials or with a
wrong password cannot open a session at all. With `tls=True` the router listens on `tls/...`
only and clients check its certificate against the fleet's own CA (confidentiality and
router authentication across hosts); identities still come from user/password.

MAVLink signing keys are the MAVLink room's: swarm.mavlink.signing.
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm.errors import TransportError
from swarm.net import keys

__all__ = [
    "ROUTER",
    "OBSERVERS",
    "identities",
    "agent_identity",
    "TlsMaterial",
    "make_tls_material",
    "access_control",
    "router_config",
    "client_config",
    "write_secure_configs",
]

ROUTER = "router"
OBSERVERS = ("recorder", "launcher")  # read-only identities

# Message kinds of the Zenoh 1.x ACL (access_control/rules/messages).
_READ_INGRESS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
# Data and declarations the router may forward to any fleet member. Declarations are needed
# too: a client only sends a put when it knows of a matching subscriber.
_READ_EGRESS = [
    "put",
    "delete",
    "liveliness_token",
    "declare_subscriber",
    "declare_queryable",
    "declare_liveliness_subscriber",
]


def agent_identity(agent_id: int) -> str:
    return f"agent{int(agent_id)}"


def identities(n_agents: int) -> list[str]:
    """Every client identity of a fleet of n agents (the router is not one)."""
    if n_agents < 1:
        raise TransportError(f"a fleet needs at least one agent, got n_agents={n_agents}")
    return ["ground"] + [agent_identity(i) for i in range(1, n_agents + 1)] + ["plant", *OBSERVERS]


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": key_exprs,
    }


def access_control(fleet: str, n_agents: int) -> dict[str, Any]:
    """The `access_control` section of the router config (Zenoh 1.10 schema)."""
    everyone = identities(n_agents)
    rules = [
        _rule("read-subscribe", "ingress", _READ_INGRESS, [keys.fleet_all(fleet)]),
        _rule("read-deliver", "egress", _READ_EGRESS, [keys.fleet_all(fleet)]),
        _rule("ground-put", "ingress", ["put", "delete"], [keys.fleet_cmd(fleet), keys.ground_all(fleet)]),
        _rule("ground-query", "ingress", ["query"], [keys.agent_config(fleet, "*")]),
        _rule("ground-replies", "egress", ["reply"], [keys.agent_config(fleet, "*")]),
        _rule("ground-token", "ingress", ["liveliness_token"], [keys.alive_role(fleet, "ground")]),
        _rule("plant-put", "ingress", ["put", "delete"], [keys.plant_all(fleet)]),
        _rule("plant-token", "ingress", ["liveliness_token"], [keys.alive_role(fleet, "plant")]),
        _rule(
            "recorder-token", "ingress", ["liveliness_token"], [keys.alive_role(fleet, "recorder")]
        ),
        # Queries reach only agents that declared a matching queryable (restricted below), so
        # an agent may receive queries on any agent's config key (also wildcard uploads).
        _rule("agent-queries", "egress", ["query"], [keys.agent_config(fleet, "*")]),
    ]
    subjects = [{"id": name, "usernames": [name]} for name in everyone]
    policies = [
        {"id": "fleet-read", "rules": ["read-subscribe", "read-deliver"], "subjects": everyone},
        {
            "id": "ground",
            "rules": ["ground-put", "ground-query", "ground-replies", "ground-token"],
            "subjects": ["ground"],
        },
        {"id": "plant", "rules": ["plant-put", "plant-token"], "subjects": ["plant"]},
        {"id": "recorder", "rules": ["recorder-token"], "subjects": ["recorder"]},
    ]
    for i in range(1, n_agents + 1):
        name = agent_identity(i)
        rules += [
            _rule(f"{name}-put", "ingress", ["put", "delete"], [keys.agent_all(fleet, i)]),
            _rule(f"{name}-serve", "ingress", ["declare_queryable", "reply"], [keys.agent_config(fleet, i)]),
            _rule(f"{name}-token", "ingress", ["liveliness_token"], [keys.alive(fleet, "agent", i)]),
        ]
        policies.append(
            {
                "id": name,
                "rules": [f"{name}-put", f"{name}-serve", f"{name}-token", "agent-queries"],
                "subjects": [name],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class TlsMaterial:
    """A fleet CA and the router's certificate signed by it (PEM files)."""

    ca_certificate: Path
    router_certificate: Path
    router_private_key: Path


_CA_CNF = """\
[req]
distinguished_name = dn
prompt = no
x509_extensions = v3_ca
[dn]
CN = {cn}
[v3_ca]
basicConstraints = critical, CA:TRUE
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
"""

_LEAF_EXT = """\
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature, keyEncipherment
extendedKeyUsage = serverAuth
subjectAltName = {san}
authorityKeyIdentifier = keyid
"""


def _openssl(args: list[str], cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise TransportError("TLS material needs the openssl command line tool, which is not on PATH")
    proc = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise TransportError(f"openssl {args[0]} failed: {proc.stderr.strip()[-300:]}")


def make_tls_material(
    directory: str | Path,
    hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
    *,
    days: int = 365,
) -> TlsMaterial:
    """A self-signed fleet CA and a router certificate for `hosts` (DNS names or IPs).

    Uses the `openssl` CLI (EC P-256 keys, PKCS#8). The CA private key is deleted afterwards:
    nothing else can be signed with it, so a new router certificate means a new CA.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    san = ",".join(("IP:" if _is_ip(h) else "DNS:") + h for h in hosts)
    with tempfile.TemporaryDirectory(dir=out) as tmp_name:
        tmp = Path(tmp_name)
        (tmp / "ca.cnf").write_text(_CA_CNF.format(cn="swarm fleet CA"))
        (tmp / "leaf.ext").write_text(_LEAF_EXT.format(san=san))
        ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
        _openssl(
            ["req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days),
             "-config", "ca.cnf", "-sha256"],
            tmp,
        )
        _openssl(
            ["req", "-new", *ec, "-keyout", "router.key", "-out", "router.csr",
             "-subj", "/CN=swarm-router"],
            tmp,
        )
        _openssl(
            ["x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", "router.pem", "-days", str(days), "-sha256",
             "-extfile", "leaf.ext"],
            tmp,
        )
        material = TlsMaterial(
            ca_certificate=out / "ca.pem",
            router_certificate=out / "router.pem",
            router_private_key=out / "router.key",
        )
        for name, dest in (
            ("ca.pem", material.ca_certificate),
            ("router.pem", material.router_certificate),
            ("router.key", material.router_private_key),
        ):
            os.replace(tmp / name, dest)
    os.chmod(material.router_private_key, 0o600)
    return material


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _check_endpoint(endpoint: str, tls: bool) -> str:
    proto, sep, rest = endpoint.partition("/")
    if not sep or not rest:
        raise TransportError(f"router endpoint {endpoint!r} is not of the form proto/host:port")
    if tls and proto != "tls":
        raise TransportError(f"router endpoint {endpoint!r}: with tls=True it must be tls/host:port")
    if not tls and proto == "tls":
        raise TransportError(f"router endpoint {endpoint!r} is TLS: pass tls=True")
    return endpoint


def _closed_discovery() -> dict[str, Any]:
    # No multicast or gossip: nobody finds or connects to anything but the configured router.
    return {"multicast": {"enabled": False, "listen": False}, "gossip": {"enabled": False}}


def router_config(
    fleet: str,
    n_agents: int,
    listen_endpoint: str,
    dictionary_file: str | Path,
    tls: TlsMaterial | None = None,
) -> dict[str, Any]:
    """The router's Zenoh config: listen endpoint, user dictionary, ACL, optional TLS."""
    _check_endpoint(listen_endpoint, tls is not None)
    link: dict[str, Any] = {}
    if tls is not None:
        link = {
            "protocols": ["tls"],
            "tls": {
                "listen_certificate": str(tls.router_certificate),
                "listen_private_key": str(tls.router_private_key),
            },
        }
    return {
        "mode": "router",
        "listen": {"endpoints": [listen_endpoint]},
        "connect": {"endpoints": []},
        "scouting": _closed_discovery(),
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}, "link": link},
        "access_control": access_control(fleet, n_agents),
    }


def client_config(
    identity: str,
    password: str,
    router_endpoint: str,
    ca_certificate: str | Path | None = None,
) -> dict[str, Any]:
    """One identity's Zenoh client config: connect to the router only, with its credentials."""
    _check_endpoint(router_endpoint, ca_certificate is not None)
    link: dict[str, Any] = {}
    if ca_certificate is not None:
        link = {"protocols": ["tls"], "tls": {"root_ca_certificate": str(ca_certificate)}}
    return {
        "mode": "client",
        "connect": {"endpoints": [router_endpoint]},
        "listen": {"endpoints": []},
        "scouting": _closed_discovery(),
        "transport": {"auth": {"usrpwd": {"user": identity, "password": password}}, "link": link},
    }


def _write_private(path: Path, text: str) -> None:
    """Write a file readable by its owner only (it holds a secret)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(path, 0o600)  # an existing file keeps its old mode through O_CREAT


def _json5(header: str, config: dict[str, Any]) -> str:
    lines = "".join(f"// {line}\n" for line in header.splitlines())
    return lines + json.dumps(config, indent=2) + "\n"


def write_secure_configs(
    directory: str | Path,
    fleet: str,
    n_agents: int,
    router_endpoint: str,
    tls: bool = False,
    *,
    listen_endpoint: str | None = None,
    relative_to: str | Path | None = None,
) -> dict[str, Path]:
    """Write the router config, the user dictionary and one client config per identity.

    Files (all mode 0600, directory 0700): router.json5, users.txt (`user:password` lines,
    read by the router only), <identity>.json5 for ground, agent1..agentN, plant, recorder
    and launcher; with tls=True also tls/ca.pem, tls/router.pem, tls/router.key (generated
    with openssl) and `router_endpoint` must be tls/host:port. Passwords are fresh random
    tokens on every call. Paths inside the configs are absolute, or relative to
    `relative_to` (the directory the processes will run in) when given. The router listens
    on `listen_endpoint` (default: `router_endpoint`, e.g. tcp/0.0.0.0:7447 behind a host name).

    Returns {"router": path, identity: path, ...}: start the router with
    `swarm router --zenoh-config <router> --listen <router_endpoint>` and every process with
    `--zenoh-mode client --zenoh-config <its identity's file> --no-scouting`.
    """
    out = Path(directory)
    fleet = keys.validate_fleet(fleet)
    _check_endpoint(router_endpoint, tls)
    listen = _check_endpoint(listen_endpoint or router_endpoint, tls)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)

    def ref(path: Path) -> str:
        if relative_to is None:
            return str(path.resolve())
        return os.path.relpath(path.resolve(), Path(relative_to).resolve())

    hosts = _endpoint_hosts(router_endpoint, listen)
    material = make_tls_material(out / "tls", hosts) if tls else None
    shown = None
    if material is not None:
        shown = TlsMaterial(
            ca_certificate=Path(ref(material.ca_certificate)),
            router_certificate=Path(ref(material.router_certificate)),
            router_private_key=Path(ref(material.router_private_key)),
        )
    passwords = {name: secrets.token_urlsafe(18) for name in identities(n_agents)}
    users = out / "users.txt"
    _write_private(users, "".join(f"{name}:{pw}\n" for name, pw in passwords.items()))
    paths: dict[str, Path] = {}
    router = out / "router.json5"
    _write_private(
        router,
        _json5(
            f"Zenoh router of fleet {fleet!r} ({n_agents} agents): user/password + ACL.\n"
            "Generated by swarm.net.security.write_secure_configs; do not edit by hand.",
            router_config(fleet, n_agents, listen, ref(users), shown),
        ),
    )
    paths[ROUTER] = router
    for name, password in passwords.items():
        path = out / f"{name}.json5"
        _write_private(
            path,
            _json5(
                f"Zenoh client identity {name!r} of fleet {fleet!r}.\n"
                "Generated by swarm.net.security.write_secure_configs; do not edit by hand.",
                client_config(
                    name, password, router_endpoint, shown.ca_certificate if shown else None
                ),
            ),
        )
        paths[name] = path
    return paths


def _endpoint_hosts(*endpoints: str) -> tuple[str, ...]:
    """Host names the router certificate must carry for clients connecting to `endpoints`."""
    hosts: list[str] = []
    for endpoint in endpoints:
        address = endpoint.partition("/")[2].split("#", 1)[0].split("?", 1)[0]
        hosts.append(address.rsplit(":", 1)[0].strip("[]"))
    hosts += ["localhost", "127.0.0.1"]
    return tuple(dict.fromkeys(h for h in hosts if h not in ("0.0.0.0", "::", "")))

