"""Request audit trail benchmark: what making one record costs a request. Prints JSON.

    python benchmarks/bench_audit_trail.py [--n 20000]

``AuditMiddleware._record`` on the datastore app's ``PATCH /runs/{run_id}``: the route taken
from the router (an answered request) and matched against the OpenAPI document (a request
the guard refused), each ``n`` times into a memory-only trail. Delivery runs on the trail's
own thread and is not in a request's time.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from services.datastore.app import create_app
from services.datastore.settings import DatastoreSettings
from shared.audit_trail import AuditMiddleware, AuditTrail
from shared.auth import Principal, Scope


class _Route:
    path = "/runs/{run_id}"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=20_000)
    args = parser.parse_args()
    logging.disable(logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(DatastoreSettings(data_dir=Path(tmp), database_url=None,
                                           db_schema=None))
        trail = AuditTrail("datastore", None, target="bench", max_queue=args.n + 1)
        middleware = AuditMiddleware(app, trail=trail, service="datastore")
        state = {"principal": Principal("svc-runner", frozenset({Scope.CONTROL}))}
        base: dict[str, Any] = {"type": "http", "method": "PATCH", "path": "/runs/abc",
                                "app": app}
        out: dict[str, float] = {}
        for label, scope in (("routed_us", {**base, "route": _Route(),
                                            "path_params": {"run_id": "abc"}}),
                             ("refused_us", base)):
            middleware._record(scope, state, datetime.now(UTC), uuid.uuid4().hex, 200)
            t = time.perf_counter()
            for _ in range(args.n):
                middleware._record(scope, state, datetime.now(UTC), uuid.uuid4().hex, 200)
            out[label] = round((time.perf_counter() - t) / args.n * 1e6, 1)
            trail = middleware.trail = AuditTrail("datastore", None, target="bench",
                                                  max_queue=args.n + 1)
    print(json.dumps({"n": args.n, "per_record": out}))


if __name__ == "__main__":
    main()
