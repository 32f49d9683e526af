"""MAVLink 2 signing keys: one place that writes, finds and reads them.

A key file holds exactly 32 raw bytes, or 64 hex digits (whitespace around them allowed).
`make_keys(directory, n)` writes `vehicle_<i>.key` (32 random raw bytes, mode 0600) for
i = 1..n; the plant takes the directory (`--mavlink-key DIR`, or a template
`keys/vehicle_{id}.key`, or one file for every vehicle), agent i its own file
(`--mavlink-key DIR/vehicle_<i>.key`). Keys differ per vehicle, so a key leaked from one agent
cannot command another vehicle.

    swarm security mavlink DIR --vehicles N     # write N keys, print their paths
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterable
from pathlib import Path

from swarm.errors import VehicleError

__all__ = ["KEY_BYTES", "key_path", "make_keys", "load_key", "load_keys"]

KEY_BYTES = 32


def key_path(directory: str | Path, vehicle_id: int) -> Path:
    """Where vehicle `vehicle_id`'s key lives in a key directory."""
    return Path(directory) / f"vehicle_{int(vehicle_id)}.key"


def make_keys(directory: str | Path, n: int) -> list[Path]:
    """One fresh random 32-byte signing key per vehicle 1..n: DIR/vehicle_<i>.key, mode 0600."""
    if n < 1:
        raise VehicleError(f"make_keys: need at least one vehicle, got n={n}")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    paths = []
    for i in range(1, n + 1):
        path = key_path(out, i)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(secrets.token_bytes(KEY_BYTES))
        os.chmod(path, 0o600)
        paths.append(path)
    return paths


def load_key(path: str | Path) -> bytes:
    """A signing key file: exactly 32 raw bytes, or 64 hex digits (surrounding whitespace ok)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise VehicleError(f"MAVLink key {path}: {exc.strerror}") from None
    if len(raw) == KEY_BYTES:
        return raw
    text = raw.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise VehicleError(
        f"MAVLink key {path} holds {len(raw)} bytes; a key file must hold 32 bytes (raw) "
        "or 64 hex digits"
    )


def load_keys(spec_path: str, vehicle_ids: Iterable[int]) -> dict[int, bytes]:
    """One 32-byte signing key per vehicle from a plant's --mavlink-key.

    - a path containing '{id}' (e.g. keys/vehicle_{id}.key): one file per vehicle id;
    - a directory: the file vehicle_<id>.key in it for each vehicle;
    - a file: the same key for every vehicle.
    """
    ids = list(vehicle_ids)
    if "{id}" in spec_path:
        return {i: load_key(spec_path.replace("{id}", str(i))) for i in ids}
    path = Path(spec_path)
    if path.is_dir():
        return {i: load_key(key_path(path, i)) for i in ids}
    key = load_key(path)
    return {i: key for i in ids}

