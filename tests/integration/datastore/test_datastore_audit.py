"""The gateway audit trail in the datastore: append (idempotent per entry id), filter, order."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest
from fastapi.testclient import TestClient

from services.datastore.app import create_app
from shared.clients.datastore import DatastoreClient
from shared.errors import EmsError
from shared.schemas.audit import AuditRecord

T0 = datetime(2026, 12, 15, 12, 0, tzinfo=UTC)


def _rec(i: int, tag: str, **kw) -> AuditRecord:
    base = dict(entry_id=f"{tag}-{i}", gateway=f"gw-{tag}", time_utc=T0 + timedelta(seconds=i),
                device="plant", point="p_bat_kw" if i % 2 else "q_rad_kw", action="write",
                requested=10.0 + i, written=10.0 + i, readback=10.0 + i, confirmed=True)
    base.update(kw)
    return AuditRecord(**base)


def test_audit_append_is_idempotent_and_filters(settings, tag):
    with TestClient(create_app(settings)) as tc:
        c = DatastoreClient(http=tc)
        recs = [_rec(i, tag) for i in range(6)]
        assert c.write_audit(recs[:4]).written == 4
        res = c.write_audit(recs)                     # a retried, longer batch
        assert (res.written, res.duplicates) == (2, 4)
        got = c.read_audit(gateway=f"gw-{tag}")
        assert [r.entry_id for r in got] == [r.entry_id for r in recs]
        assert got[3] == recs[3]
        odd = c.read_audit(gateway=f"gw-{tag}", point="p_bat_kw")
        assert [r.entry_id for r in odd] == [f"{tag}-{i}" for i in (1, 3, 5)]
        window = c.read_audit(gateway=f"gw-{tag}", start_utc=T0 + timedelta(seconds=2),
                              end_utc=T0 + timedelta(seconds=4))
        assert [r.entry_id for r in window] == [f"{tag}-2", f"{tag}-3"]
        fb = _rec(9, tag, action="fallback_clear_enable", point="enable", requested=0.0,
                  written=0.0, readback=None, confirmed=None, error="x" * 10,
                  reason="lease expired")
        c.write_audit([fb])
        assert c.read_audit(gateway=f"gw-{tag}", action="fallback_clear_enable") == [fb]


def test_audit_refuses_bad_records_and_needs_the_token(settings, tag):
    secured = settings.model_copy(update={"api_token": "s3cret"})
    with TestClient(create_app(secured)) as tc:
        anon = DatastoreClient(http=tc)
        with pytest.raises(EmsError) as err:
            anon.write_audit([_rec(0, tag)])
        assert err.value.code.value == "unauthorized"
        resp = tc.post("/audit", json={"records": [{"entry_id": "a b"}]},
                       headers={"Authorization": "Bearer s3cret"})
        assert resp.status_code == 422
        # reads need the token too (issue 28)
        assert DatastoreClient(http=tc, token="s3cret").read_audit(gateway=f"gw-{tag}") == []
