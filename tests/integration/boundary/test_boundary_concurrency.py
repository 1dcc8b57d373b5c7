"""Two processes building the same year at once leave one valid file (real processes, disk)."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
from pathlib import Path

from shared.boundary.store import clear_cache, load_year

NAME = "synthetic-seed5"


def _build(data_dir: str) -> str:
    _, meta = load_year(NAME, 2023, Path(data_dir))
    return meta.sha256


def test_parallel_builders_do_not_corrupt(tmp_path):
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        shas = pool.map(_build, [str(tmp_path)] * 2)
    assert shas[0] == shas[1]
    folder = tmp_path / "datasets" / NAME
    assert hashlib.sha256((folder / "2023.parquet").read_bytes()).hexdigest() == shas[0]
    assert not list(folder.glob("*.tmp"))
    clear_cache()
    df, meta = load_year(NAME, 2023, tmp_path, build_missing=False)
    assert meta.sha256 == shas[0] and len(df) == 17520
