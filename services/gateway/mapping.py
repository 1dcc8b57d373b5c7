"""``python -m services.gateway.mapping schema | check FILE [--building B]``: the command the
README documents; the mapping model is :mod:`shared.fieldmap.mapping`."""

from shared.fieldmap.mapping import main

if __name__ == "__main__":   # pragma: no cover
    raise SystemExit(main())
