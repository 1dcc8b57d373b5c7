"""Every run of the study has every step once: run inside a service container of the stack.

    podman exec -i <project>_datastore_1 python - EXPECTED_JSON < deploy/check_steps.py

EXPECTED_JSON maps run ids to their number of steps (the reference report's wall_time.json
"steps"). Reads each run's steps from the datastore (the container's settings: EMS_DATASTORE_URL,
the token from EMS_API_TOKEN_FILE, EMS_TLS_CA_FILE) and checks: the run is finished, its steps are 0 .. n-1, each once, n as expected.
Prints one JSON line per run; exit code 1 if any run fails.
"""

from __future__ import annotations

import json
import sys

from shared.clients.datastore import DatastoreClient
from shared.settings import ClientUrls, ServiceSettings


def main() -> int:
    expected: dict[str, int] = json.loads(sys.argv[1])
    settings = ServiceSettings()
    client = DatastoreClient(ClientUrls().datastore_url, token=settings.api_tokens(),
                             timeout_s=60.0, tls=settings.client_tls())
    bad = 0
    try:
        runs = {r.run_id: r for r in client.list_runs()}
        for run_id, n in sorted(expected.items()):
            run = runs.get(run_id)
            steps = [r.step for r in client.read_steps(run_id)] if run else []
            ok = (run is not None and str(run.status.value) == "finished"
                  and steps == list(range(n)))
            bad += not ok
            print(json.dumps({"run_id": run_id, "ok": ok,
                              "status": None if run is None else str(run.status.value),
                              "steps": len(steps), "distinct": len(set(steps)), "expected": n}))
        extra = sorted(set(runs) - set(expected))
        if extra:
            print(json.dumps({"unexpected_runs": extra}))
            bad += 1
    finally:
        client.close()
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
