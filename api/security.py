"""API keys with roles: read < operate < admin, sent in the ``X-API-Key`` header.

A key file (JSON or TOML, by its suffix; TOML unless it ends in .json) holds only the keys'
SHA-256 hashes, never the keys:

    JSON  {"keys": {"<sha256 hex of the key>": {"role": "admin", "name": "cell-admin"}}}
    TOML  [keys.<sha256 hex of the key>]
          role = "operate"
          name = "mes"

``python -c "import api.security as s; print(s.hash_key('the key'))"`` gives a key's hash.
Without a configured key file the service generates one admin key on first start, writes its
hash to <data_dir>/api-keys.json (mode 0600) and prints the key once; to get a new one, delete
that file and restart.
"""

from __future__ import annotations

import enum
import hashlib
import json
import os
import re
import secrets
import tomllib
from dataclasses import dataclass
from pathlib import Path

from fastapi import Request, Security
from fastapi.security import APIKeyHeader

from .errors import Forbidden, Unauthorized
from .settings import ConfigError, Settings

__all__ = ["Role", "Principal", "KeyRing", "hash_key", "load_key_file", "prepare_keys", "require", "API_KEY_HEADER"]

API_KEY_HEADER = "X-API-Key"
_HASH_RE = re.compile(r"^[0-9a-f]{64}$")


class Role(enum.IntEnum):
    """Ordered: a role may do everything the roles below it may."""

    read = 1
    operate = 2
    admin = 3


@dataclass(frozen=True)
class Principal:
    """Who made a request: the key's name and role."""

    name: str
    role: Role


def hash_key(key: str) -> str:
    """SHA-256 hex digest of a key, as stored in key files."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


class KeyRing:
    """Key hashes -> principals. entries: {sha256 hex: Principal}."""

    def __init__(self, entries: dict[str, Principal]):
        self._entries = dict(entries)

    def __len__(self) -> int:
        return len(self._entries)

    def lookup(self, key: str | None) -> Principal | None:
        """The principal of ``key``, or None for a missing or unknown key."""
        if not key:
            return None
        # Only the hash meets the table, so a lookup's timing tells nothing about stored keys.
        return self._entries.get(hash_key(key))

    @classmethod
    def from_mapping(cls, raw, source: str) -> KeyRing:
        """Validate a key file's contents ({"keys": {hash: {"role", "name"}}})."""
        if not isinstance(raw, dict) or not isinstance(raw.get("keys"), dict):
            raise ConfigError(f"{source}: key file must hold a table 'keys' of key hash -> {{role, name}}")
        entries = {}
        for h, entry in raw["keys"].items():
            where = f"{source}: key keys.{h}"
            if not _HASH_RE.match(h):
                raise ConfigError(f"{where}: not a SHA-256 hex digest (64 lower-case hex digits); store hashes, not keys")
            if not isinstance(entry, dict) or set(entry) - {"role", "name"}:
                raise ConfigError(f"{where}: must be a table with 'role' and 'name' only")
            role = entry.get("role")
            if role not in Role.__members__:
                raise ConfigError(f"{where}: role {role!r} is not one of {', '.join(Role.__members__)}")
            name = entry.get("name")
            if not isinstance(name, str) or not name:
                raise ConfigError(f"{where}: 'name' must be a non-empty string")
            entries[h] = Principal(name, Role[role])
        if not entries:
            raise ConfigError(f"{source}: key file holds no keys; nobody could use the service")
        return cls(entries)


def load_key_file(path: str | Path) -> KeyRing:
    """Read a JSON (.json) or TOML key file; ConfigError names the file, key and reason."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the API key file: {e.strerror or e}") from None
    try:
        raw = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: API key file is not valid {path.suffix.lstrip('.').upper() or 'TOML'}: {e}") from None
    return KeyRing.from_mapping(raw, str(path))


def _write_private(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def prepare_keys(settings: Settings) -> tuple[KeyRing, str | None]:
    """The key ring the service uses, and a newly generated admin key (to print once) or None.

    With service.api_key_file set, that file must exist. Otherwise <data_dir>/api-keys.json is
    used, generated with one admin key on first start."""
    svc = settings.service
    if svc.api_key_file is not None:
        return load_key_file(svc.api_key_file), None
    path = svc.generated_key_path
    if path.exists():
        return load_key_file(path), None
    key = secrets.token_urlsafe(32)
    _write_private(path, json.dumps({"keys": {hash_key(key): {"role": "admin", "name": "generated-admin"}}}, indent=2) + "\n")
    return load_key_file(path), key


# auto_error=False: a missing key is reported by require() in the service's own error format.
_api_key = APIKeyHeader(name=API_KEY_HEADER, auto_error=False, description="API key; roles read < operate < admin")


def require(role: Role):
    """A FastAPI dependency: the request's Principal, if its key has at least ``role``.

    Unauthorized (401) without a known key, Forbidden (403) with a key of a lower role."""

    # async: a pure lookup, so no threadpool hop (see routes.deps)
    async def check(request: Request, key: str | None = Security(_api_key)) -> Principal:
        keyring: KeyRing = request.app.state.keyring
        who = keyring.lookup(key)
        if who is None:
            raise Unauthorized(
                f"missing {API_KEY_HEADER} header" if not key else f"unknown API key in the {API_KEY_HEADER} header"
            )
        if who.role < role:
            raise Forbidden(f"key {who.name!r} has role {who.role.name}; {request.method} {request.url.path} needs {role.name}")
        return who

    return check
