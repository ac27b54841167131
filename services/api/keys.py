"""API keys: kept only as SHA-256 digests, compared in constant time, any number per tenant (for rotation).

`SITCOMS3D_API_KEYS` lists comma-separated entries, either `key:tenant` (hashed when the app starts; the plain
key stays in the environment) or `sha256:<64 hex digits>:tenant` (what `sitcoms3d api-key KEY TENANT` prints, so the
plain key need not be stored anywhere on the server). Several entries may name one tenant: add the new key,
move clients over, remove the old one.
"""

from __future__ import annotations

import hashlib
import hmac
import re
from dataclasses import dataclass

_HASHED = re.compile(r"^sha256:([0-9a-f]{64}):(.+)$")


def key_digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8")).digest()


def hashed_entry(key: str, tenant: str) -> str:
    """The `sha256:…:tenant` form of a key, for SITCOMS3D_API_KEYS."""
    return f"sha256:{key_digest(key).hex()}:{tenant}"


@dataclass(frozen=True)
class ApiKeyTable:
    entries: tuple[tuple[bytes, str], ...]  # (digest, tenant)

    @classmethod
    def parse(cls, text: str) -> "ApiKeyTable":
        entries: list[tuple[bytes, str]] = []
        for raw in (p.strip() for p in text.split(",")):
            if not raw:
                continue
            hashed = _HASHED.match(raw)
            if hashed:
                entries.append((bytes.fromhex(hashed.group(1)), hashed.group(2)))
                continue
            key, sep, tenant = raw.rpartition(":")
            if not sep or not key or not tenant or raw.startswith("sha256:"):
                raise ValueError("a SITCOMS3D_API_KEYS entry is neither 'key:tenant' nor 'sha256:<64 hex>:tenant'")
            entries.append((key_digest(key), tenant))
        return cls(tuple(entries))

    def __len__(self) -> int:
        return len(self.entries)

    def tenant_for(self, presented: str | None) -> str | None:
        """The tenant whose key this is; every entry is compared, so the time does not tell which one matched."""
        if not presented:
            return None
        digest = key_digest(presented)
        found: str | None = None
        for stored, tenant in self.entries:
            if hmac.compare_digest(stored, digest):
                found = tenant
        return found
