"""``python -m services.gateway.examples``: writes the shipped example mappings (:mod:`shared.fieldmap.examples`)."""

from shared.fieldmap.examples import write_shipped

if __name__ == "__main__":   # pragma: no cover - a maintenance command
    for p in write_shipped():
        print(p)
