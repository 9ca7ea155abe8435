"""The figures of docs/reliability.md that the reliability tests measure: runs ``tests/test_security.py``,
``tests/test_recovery.py`` and ``tests/test_load.py`` (in one process, ``-n 0``) with ``GSE_FIGURES`` set, so each
test writes down what it measured (``tests/figures.py``), and prints them per group as JSON: the signing test's
packet counts and the number of source files scanned for code from data; the cut points tried and recovered
exactly and the data lost to a ``kill -9``; the station's capacity and the loads below and above it, the garbage
and many-payload runs. The tests' own assertions decide pass or fail; this script only reports (its exit code is
pytest's).

Usage: ``python3 bench/reliability_figures.py [--only security|recovery|load ...] [-- PYTEST ARGS]``; with
``GSE_SOAK=1`` in the environment the below-capacity load test runs 60 s (``GSE_SOAK_S`` another length).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "..")
FILES = {"security": "tests/test_security.py", "recovery": "tests/test_recovery.py", "load": "tests/test_load.py"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=sorted(FILES), default=list(FILES))
    ap.add_argument("pytest_args", nargs="*", help="more pytest arguments (after --)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "figures.jsonl")
        env = dict(os.environ, GSE_FIGURES=path)
        cmd = [sys.executable, "-m", "pytest", "-q", "-n", "0", *(FILES[g] for g in args.only), *args.pytest_args]
        code = subprocess.run(cmd, cwd=ROOT, env=env).returncode
        figures: dict = {}
        if os.path.exists(path):
            with open(path, encoding="utf-8") as f:
                for line in f:
                    r = json.loads(line)
                    figures.setdefault(r["group"], {}).setdefault(r["name"], []).append(r["value"])
    if "load" in figures:
        figures["load"]["soak_seconds"] = [float(os.environ.get("GSE_SOAK_S", "60"))
                                           if os.environ.get("GSE_SOAK") == "1" else 5.0]
    for group in args.only:
        got = {k: v[0] if len(v) == 1 else v for k, v in figures.get(group, {}).items()}
        print(f"{group.upper()} FIGURES", json.dumps(got, sort_keys=True))
    return code


if __name__ == "__main__":
    sys.exit(main())
