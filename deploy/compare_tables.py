"""The study's tables against a reference report, cell by cell, as printed.

    python3 deploy/compare_tables.py REFERENCE_DIR REPORT_DIR

Every ``*.csv`` of REFERENCE_DIR (e.g. docs/study-quick, the published quick study) must be in
REPORT_DIR with the same header and the same cells, text for text: the study is deterministic,
so the same table is expected to every printed digit. Only ``versions.csv``'s
``code_version`` is left out (it names the build, a git describe where there is a .git).
Standard library only: runs on the host without the project installed.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

IGNORED_COLUMNS = {"versions.csv": {"code_version"}}


def _read(path: Path) -> list[list[str]]:
    with path.open(newline="") as fh:
        return list(csv.reader(fh))


def compare(ref_dir: Path, out_dir: Path) -> list[str]:
    problems: list[str] = []
    refs = sorted(ref_dir.glob("*.csv"))
    if not refs:
        return [f"no CSV tables in {ref_dir}"]
    for ref_path in refs:
        out_path = out_dir / ref_path.name
        if not out_path.is_file():
            problems.append(f"{ref_path.name}: missing in {out_dir}")
            continue
        ref, out = _read(ref_path), _read(out_path)
        if not ref or not out or ref[0] != out[0]:
            problems.append(f"{ref_path.name}: header {out[:1]} != {ref[:1]}")
            continue
        skip = {i for i, c in enumerate(ref[0]) if c in IGNORED_COLUMNS.get(ref_path.name, ())}
        if len(ref) != len(out):
            problems.append(f"{ref_path.name}: {len(out) - 1} rows, reference {len(ref) - 1}")
        cells = 0
        for r, (a, b) in enumerate(zip(ref[1:], out[1:], strict=False), start=1):
            for c, (x, y) in enumerate(zip(a, b, strict=False)):
                if c in skip:
                    continue
                cells += 1
                if x != y:
                    problems.append(f"{ref_path.name} row {r} ({a[0]}) {ref[0][c]}: {y} != {x}")
        print(f"{ref_path.name}: {len(ref) - 1} rows, {cells} cells compared")
    return problems


def main() -> int:
    ref_dir, out_dir = Path(sys.argv[1]), Path(sys.argv[2])
    problems = compare(ref_dir, out_dir)
    for p in problems[:50]:
        print("DIFFERS", p)
    print("tables identical to the reference" if not problems
          else f"{len(problems)} differences to the reference")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
