"""Before/after on the same machine in the same session (issue 13): ``bench_sil.py`` run
alternately against a base revision and the working tree, and the medians side by side.

The base revision is checked out as a git worktree in a temporary directory (its build
artefacts — the twin FMU's shared library — copied from this tree), and this tree's
``bench_sil.py`` drives both, each with ``PYTHONPATH`` pointing at its own code, so both
are measured the same way. Runs alternate (base, head, base, head, …) so that a machine whose
speed drifts — a shared, virtual 2-core machine does — weighs on both alike. Prints JSON: per
figure the median over the repetitions and the range, for base and head.

    python benchmarks/compare_revisions.py --base c70bbfe --reps 3 --days 10
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BUILT = ["services/twin/fmu/resems_twin.so"]   # untracked build artefacts the code needs


def figures(out: dict[str, Any]) -> dict[str, float]:
    """The figures of one ``bench_sil.py`` answer that the comparison reports."""
    row = {
        "step_median_ms": out["step"]["median_ms"],
        "step_p95_ms": out["step"]["p95_ms"],
        "controller_cycle_median_ms": out["by_call"]["controller_cycle"]["median_ms"],
        "twin_advance_median_ms": out["by_call"]["twin_advance"]["median_ms"],
        "solve_median_ms": out["controller_solver"]["median_ms"],
        "cpu_ms_per_step_total": out["cpu_ms_per_step_total"],
        "steps_per_s_the_cores_allow": out["steps_per_s_the_cores_allow"],
    }
    row |= {f"cpu_ms_per_step.{k}": v for k, v in out["cpu_ms_per_step"].items()}
    for name, mb in out["memory_rss_mb"]["end"].items():
        row[f"rss_growth_mb_after_steady.{name}"] = round(
            mb - out["memory_rss_mb"]["steady_from"][name], 1)
    return row


def bench(tree: Path, args: argparse.Namespace) -> dict[str, Any]:
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_sil.py"), "--days", str(args.days),
           "--warmup-days", str(args.warmup_days), "--scenario", args.scenario]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"bench_sil.py failed on {tree}:\n{done.stderr[-2000:]}")
    return dict(json.loads(done.stdout))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the revision to compare against (git rev)")
    ap.add_argument("--reps", type=int, default=3, help="runs of each, alternating")
    ap.add_argument("--days", type=int, default=10)
    ap.add_argument("--warmup-days", type=float, default=1.0)
    ap.add_argument("--scenario", default="S0")
    args = ap.parse_args()

    base_rev = subprocess.run(["git", "rev-parse", "--short", args.base], cwd=ROOT, text=True,
                              capture_output=True, check=True).stdout.strip()
    head_rev = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, text=True,
                              capture_output=True, check=True).stdout.strip()
    work = Path(tempfile.mkdtemp(prefix="compare-revisions-"))
    base_tree = work / "base"
    subprocess.run(["git", "worktree", "add", "--detach", str(base_tree), base_rev], cwd=ROOT,
                   check=True, capture_output=True)
    try:
        for rel in BUILT:
            if (ROOT / rel).exists():
                shutil.copy2(ROOT / rel, base_tree / rel)
        rows: dict[str, list[dict[str, float]]] = defaultdict(list)
        for i in range(args.reps):
            for name, tree in (("base", base_tree), ("head", ROOT)):
                rows[name].append(figures(bench(tree, args)))
                print(f"run {i + 1}/{args.reps} of {name} done", file=sys.stderr)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(base_tree)], cwd=ROOT,
                       check=False, capture_output=True)
        shutil.rmtree(work, ignore_errors=True)

    table: dict[str, dict[str, Any]] = {}
    for key in rows["base"][0]:
        table[key] = {}
        for name in ("base", "head"):
            values = [r[key] for r in rows[name] if key in r]
            table[key][name] = {"median": round(statistics.median(values), 2),
                                "min": min(values), "max": max(values)}
    print(json.dumps({"benchmark": "compare_revisions", "base": base_rev, "head": head_rev,
                      "reps": args.reps, "days": args.days, "warmup_days": args.warmup_days,
                      "scenario": args.scenario, "load_average_1_5_15": list(os.getloadavg()),
                      "figures": table}, indent=2))


if __name__ == "__main__":
    main()
