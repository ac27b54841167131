"""API keys: hashed entries, several keys per tenant, and the spec's apiKey security scheme."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from services.api.keys import ApiKeyTable, hashed_entry
from services.api.main import create_app
from services.api.openapi import spec_document
from shared.config import Settings
from tests.api.test_api import API_REDIS


def test_plain_and_hashed_entries_name_their_tenants():
    table = ApiKeyTable.parse(f"old-key:acme,{hashed_entry('new-key', 'acme')}, k3:globex")
    assert [table.tenant_for(k) for k in ("old-key", "new-key", "k3")] == ["acme", "acme", "globex"]
    assert table.tenant_for("new") is None and table.tenant_for("") is None and table.tenant_for(None) is None
    # only digests are kept: the plain key is nowhere in the table
    assert all(b"old-key" not in digest for digest, _ in table.entries)


@pytest.mark.parametrize("text", ["no-colon-secret", ":acme", "secret-key:", "sha256:abc:acme"])
def test_malformed_entries_are_refused_without_echoing_the_key(text):
    with pytest.raises(ValueError) as info:
        ApiKeyTable.parse(text)
    assert text not in str(info.value)


def test_a_hashed_key_authenticates_requests(tmp_path):
    settings = Settings(redis_url=API_REDIS, store_root=tmp_path / "store", allowed_roots=[tmp_path],
                        api_keys=f"{hashed_entry('rotated-key', 'acme')},first-key:acme")
    with TestClient(create_app(settings)) as client:
        for key in ("rotated-key", "first-key"):
            r = client.get("/v1/episodes", headers={"X-API-Key": key})
            assert r.status_code == 200, r.text
        assert client.get("/v1/episodes", headers={"X-API-Key": hashed_entry("rotated-key", "acme")}).status_code == 401


def test_spec_declares_the_api_key_scheme_on_every_tenant_operation():
    spec = spec_document()
    scheme = spec["components"]["securitySchemes"]["APIKeyHeader"]
    assert scheme == {"type": "apiKey", "in": "header", "name": "X-API-Key", "description": "the tenant's API key"}
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            if path == "/healthz":
                assert "security" not in op
            else:
                assert op.get("security") == [{"APIKeyHeader": []}], (method, path)
