"""The first run a user sees: the README's main job (`gse replay --out DIR --force`) with an empty compile cache,
then again with the cache it filled (the baseline, run side by side).

    python3 bench/first_run.py [--runs N] [--gse PATH]

Prints, per run, the wall time, the part `gse.cli.startup.prepare` spent compiling (its "done in N s" line), the
station's own elapsed time (summary.json) and the exit code, and the cold/warm ratio. Figures: docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path


def one(gse: str, cache: str, out: Path) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    t0 = time.perf_counter()
    r = subprocess.run([gse, "replay", "--out", str(out), "--force"], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    m = re.search(r"done in (\d+) s", r.stderr)
    s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    return {"wall_s": wall, "compile_s": float(m.group(1)) if m else 0.0, "code": r.returncode,
            "run_s": s.get("wall_clock", {}).get("elapsed_s"),
            "compiled_during_run": s.get("startup", {}).get("compiled_during_run")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--gse", default=shutil.which("gse") or "gse")
    args = ap.parse_args()
    cold, warm = [], []
    for k in range(args.runs):
        with tempfile.TemporaryDirectory() as d:
            cold.append(one(args.gse, f"{d}/cache", Path(d) / "cold"))
            warm.append(one(args.gse, f"{d}/cache", Path(d) / "warm"))
        print(f"run {k}: cold {cold[-1]}\n       warm {warm[-1]}")
    c = statistics.median(r["wall_s"] for r in cold)
    w = statistics.median(r["wall_s"] for r in warm)
    print(f"median wall: cold {c:.1f} s (compiling {statistics.median(r['compile_s'] for r in cold):.0f} s), "
          f"warm {w:.1f} s; cold/warm {c / w:.1f}x; exit codes {[r['code'] for r in cold + warm]}")


if __name__ == "__main__":
    main()
