"""Step records ↔ table rows, content hashes, and columnar decoding (pure: numpy, pydantic).

Per-zone lists are stored as float64 little-endian blobs; :func:`decode_array_column` turns a
column of blobs into an (n, width) array with one ``frombuffer`` when the widths agree.
"""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np

from shared.errors import InvalidInput
from shared.schemas.datastore import StepRecord

FLOAT_DTYPE = np.dtype("<f8")
US_PER_S = 1_000_000
EPOCH = datetime(1970, 1, 1, tzinfo=UTC)

# How every StepRecord field is stored (a unit test checks that this covers all fields).
SCALAR_FIELDS = (
    "warmup", "e_bat_kwh", "theta_air_degc", "p_dem_kw", "p_pv_kw", "tod_h", "dow",
    "p_bat_kw", "p_chp_kw", "p_grid_kw", "model_name", "model_version", "solver",
    "solver_status", "solve_time_s", "solver_iterations", "objective",
)
ARRAY_FIELDS = ("theta_degc", "p_server_kw", "q_heat_kw", "q_cool_kw", "x_hat_next_degc",
                "eps_tilde_0", "residual_prev")
JSON_FIELDS = ("delivered", "next_move", "cost_terms", "degraded")
MATRIX_FIELDS = ("eps_tilde_horizon",)
SPECIAL_FIELDS = ("step", "time_utc")

# What GET /runs/{id}/columns can return; ``delivered`` is flattened to ``delivered_<key>``
# (lists to ``delivered_<key>_<i>``); ε̃'s horizon is only in the step records.
COLUMN_FIELDS = ("step", "time_utc", *SCALAR_FIELDS, *ARRAY_FIELDS, "cost_terms", "degraded",
                 "delivered")


def flatten_dicts(prefix: str, values: list[Any]) -> dict[str, np.ndarray]:
    """Dicts of scalars and lists (one per row, or None) → float columns ``<prefix><key>``
    and ``<prefix><key>_<i>``; NaN where a row lacks a value."""
    rows = [v if isinstance(v, dict) else (json.loads(v) if isinstance(v, str) else {})
            for v in values]
    widths: dict[str, int | None] = {}
    for row in rows:
        for key, val in row.items():
            if isinstance(val, list):
                widths[key] = max(widths.get(key) or 0, len(val))
            elif isinstance(val, int | float) and not isinstance(val, bool):
                widths.setdefault(key, None)
    out: dict[str, np.ndarray] = {}
    n = len(rows)
    for key in sorted(widths):
        width = widths[key]
        if width is None:
            col = np.full(n, np.nan)
            for r, row in enumerate(rows):
                col[r] = _as_float(row.get(key))
            out[prefix + key] = col
        else:
            mat = np.full((n, width), np.nan)
            for r, row in enumerate(rows):
                vals = row.get(key)
                if isinstance(vals, list):
                    mat[r, : len(vals)] = [_as_float(v) for v in vals]
            for i in range(width):
                out[flat_name(prefix + key, i)] = mat[:, i]
    return out


def _as_float(value: Any) -> float:
    """A stored free-form value as a column float; NaN for what is not a usable number (a text,
    a flag, a number beyond float64 — rows written before the datastore checked them)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return float("nan")
    try:
        f = float(value)
    except OverflowError:
        return float("nan")
    return f if np.isfinite(f) else float("nan")


def to_us(t: datetime) -> int:
    """Microseconds since the Unix epoch of an aware timestamp (exact, no float)."""
    delta = t.astimezone(UTC) - EPOCH
    return (delta.days * 86_400 + delta.seconds) * US_PER_S + delta.microseconds


def from_us(us: int) -> datetime:
    return EPOCH + timedelta(microseconds=int(us))


def iso_utc(us: int) -> str:
    """ISO 8601 with a ``Z`` suffix, as pydantic serialises an UTC datetime."""
    return from_us(us).isoformat().replace("+00:00", "Z")


FREE_FORM_FIELDS = frozenset({"delivered", "cost_terms"})  # dicts: key order is not content


def iso_utc_many(us: Any) -> list[str]:
    """:func:`iso_utc` of many times at once (numpy; the same text as pydantic writes)."""
    a = np.asarray(us, dtype=np.int64)
    if a.size and not (a % US_PER_S == 0).all():
        return [iso_utc(t) for t in a.tolist()]
    return np.datetime_as_string(a.astype("datetime64[us]"), unit="s", timezone="UTC").tolist()


def canonical_json(record: StepRecord) -> str:
    """The record's JSON with dict keys sorted: equal content ⇔ equal text.

    The typed fields go through pydantic's serializer (fixed field order, UTC ``Z`` times,
    shortest round-trip floats — fast for the long horizon lists); only the free-form dicts
    need sorting, done by ``json``.
    """
    typed = record.model_dump_json(exclude=set(FREE_FORM_FIELDS))
    free = json.dumps({k: getattr(record, k) for k in sorted(FREE_FORM_FIELDS)},
                      sort_keys=True, separators=(",", ":"), allow_nan=False)
    return f"{typed}|{free}"


def content_hash(record: StepRecord) -> str:
    """sha256 of the record's canonical JSON: equal content ⇔ equal hash (DESIGN §7)."""
    return hashlib.sha256(canonical_json(record).encode()).hexdigest()


def pack_floats(values: Any) -> bytes | None:
    if values is None:
        return None
    return np.asarray(values, dtype=FLOAT_DTYPE).tobytes()


def unpack_floats(blob: bytes | None) -> list[float] | None:
    if blob is None:
        return None
    return np.frombuffer(blob, dtype=FLOAT_DTYPE).tolist()


def record_to_row(run_id: str, record: StepRecord, digest: str | None = None) -> dict[str, Any]:
    row: dict[str, Any] = {
        "run_id": run_id,
        "step": record.step,
        "time_utc_us": to_us(record.time_utc),
        "content_hash": digest or content_hash(record),
    }
    for name in SCALAR_FIELDS:
        row[name] = getattr(record, name)
    for name in ARRAY_FIELDS:
        row[name] = pack_floats(getattr(record, name))
    horizon = record.eps_tilde_horizon
    if horizon is None:
        row["eps_tilde_horizon"] = None
        row["eps_tilde_horizon_rows"] = None
    else:
        widths = {len(r) for r in horizon}
        if len(widths) > 1:
            raise InvalidInput(f"step {record.step}: eps_tilde_horizon rows differ in length")
        row["eps_tilde_horizon"] = pack_floats(np.asarray(horizon, dtype=FLOAT_DTYPE).ravel())
        row["eps_tilde_horizon_rows"] = len(horizon)
    row["delivered"] = record.delivered
    row["next_move"] = None if record.next_move is None else record.next_move.model_dump()
    row["cost_terms"] = dict(record.cost_terms)
    row["degraded"] = list(record.degraded)
    return row


def row_to_dict(row: Any) -> dict[str, Any]:
    """A stored row (SQLAlchemy Row mapping) → the StepRecord's JSON-able dict."""
    m = row._mapping if hasattr(row, "_mapping") else row
    out: dict[str, Any] = {"step": m["step"], "time_utc": iso_utc(m["time_utc_us"])}
    for name in SCALAR_FIELDS:
        out[name] = m[name]
    out["warmup"] = bool(m["warmup"])
    for name in ARRAY_FIELDS:
        out[name] = unpack_floats(m[name])
    blob, n_rows = m["eps_tilde_horizon"], m["eps_tilde_horizon_rows"]
    if blob is None:
        out["eps_tilde_horizon"] = None
    else:
        flat = np.frombuffer(blob, dtype=FLOAT_DTYPE)
        out["eps_tilde_horizon"] = flat.reshape(n_rows, -1).tolist() if n_rows else []
    out["delivered"] = m["delivered"]
    out["next_move"] = m["next_move"]
    out["cost_terms"] = m["cost_terms"]
    out["degraded"] = m["degraded"]
    return out


def row_to_record(row: Any) -> StepRecord:
    return StepRecord.model_validate(row_to_dict(row))


def decode_array_column(blobs: list[bytes | None]) -> tuple[np.ndarray, np.ndarray]:
    """Blobs of one per-zone field → (values (n, width) float64, present (n,) bool).

    Width is the longest list; shorter or missing lists are NaN-padded and, for missing
    ones, ``present`` is False.
    """
    n = len(blobs)
    present = np.fromiter((b is not None for b in blobs), dtype=bool, count=n)
    lengths = {len(b) for b in blobs if b is not None}
    if not lengths:
        return np.empty((n, 0)), present
    if len(lengths) == 1 and present.all():
        width = lengths.pop() // FLOAT_DTYPE.itemsize
        joined = b"".join(b for b in blobs if b is not None)  # all present here
        return np.frombuffer(joined, dtype=FLOAT_DTYPE).reshape(n, width), present
    width = max(lengths) // FLOAT_DTYPE.itemsize
    out = np.full((n, width), np.nan)
    for i, b in enumerate(blobs):
        if b is not None:
            v = np.frombuffer(b, dtype=FLOAT_DTYPE)
            out[i, : v.size] = v
    return out, present


def flat_name(field: str, i: int) -> str:
    """Column name of zone i (0-based) of a per-zone field: ``theta_degc_1`` for i = 0."""
    return f"{field}_{i + 1}"
