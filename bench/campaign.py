"""``gse campaign`` on two workers against one process (issue 17): the speed-up of a 16-log campaign.

Makes (once, in ``--data-dir``) ``--logs`` distinct ``.tlog`` passes of the ``spin_40rpm`` scenario, ``--minutes``
long each, seeds 1…N (``replay.payload.simulate`` through ``replay.recordings.write_tlog``). Then, interleaved for
``--rounds`` rounds, best wall time of each:

- **one process**: ``gse.cli.commands.analyze_file`` of every log one after the other in this process (what ``gse analyze``
  does per log), the compiled code already loaded;
- **campaign**: ``gse.cli.campaign.run_campaign`` of the same logs on a fresh ``LocalCluster`` of ``--workers`` worker
  processes into an empty directory (nothing reused), cluster start-up and each worker's compiled-code load
  included.

Both write per-log reports (``--no-report`` to leave them out, as ``gse campaign --no-report`` does). Prints the
two times and the ratio; the campaign's table must give every log the verdict the one-process run gave.

Usage: ``python bench/campaign.py [--logs 16] [--minutes 10] [--workers 2] [--rounds 2] [--data-dir DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))


def make_logs(data_dir: str, n: int, minutes: float) -> list[str]:
    from dataclasses import replace

    from replay.payload import simulate
    from replay.recordings import write_tlog
    from replay.scenario import load_scenario

    os.makedirs(data_dir, exist_ok=True)
    scn = load_scenario("spin_40rpm")
    scn = replace(scn, duration_s=minutes * 60.0)
    paths = []
    for seed in range(1, n + 1):
        p = os.path.join(data_dir, f"pass_{minutes:g}min_seed{seed:02d}.tlog")
        if not os.path.exists(p):
            write_tlog(p + ".part", simulate(scn, seed=seed))
            os.replace(p + ".part", p)
        paths.append(p)
    return paths


def one_process(paths: list[str], write_report: bool) -> tuple[float, dict]:
    from gse.cli.commands import analysis_config, analyze_file

    verdicts = {}
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        for i, p in enumerate(paths):
            res = analyze_file(p, os.path.join(d, str(i)), analysis_config(p, None), write_report=write_report)
            verdicts[os.path.basename(p)] = res.summary["verdict"]
        return time.perf_counter() - t, verdicts


def campaign(paths: list[str], workers: int, write_report: bool) -> tuple[float, dict]:
    from gse.cli.campaign import run_campaign

    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        res = run_campaign(paths, os.path.join(d, "c"), workers=workers, quiet=True, write_report=write_report,
                           progress=False)
        dt = time.perf_counter() - t
        rows = json.load(open(os.path.join(d, "c", "campaign.json")))["rows"]
    return dt, {os.path.basename(r["path"]): r["verdict"] for r in rows}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=16)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-report", action="store_true")
    ap.add_argument("--data-dir", default=os.path.join(tempfile.gettempdir(), "gse-bench-campaign"))
    a = ap.parse_args()
    from gse.cli.startup import prepare

    prepare()
    paths = make_logs(a.data_dir, a.logs, a.minutes)
    size = sum(os.path.getsize(p) for p in paths)
    print(f"{len(paths)} logs of {a.minutes:g} min ({size / 1e6:.0f} MB), reports {'off' if a.no_report else 'on'}")
    best_one = best_camp = float("inf")
    for r in range(a.rounds):
        t1, v1 = one_process(paths, not a.no_report)
        t2, v2 = campaign(paths, a.workers, not a.no_report)
        assert v1 == v2, (v1, v2)
        best_one, best_camp = min(best_one, t1), min(best_camp, t2)
        print(f"round {r + 1}: one process {t1:.1f} s, campaign on {a.workers} workers {t2:.1f} s")
    print(f"best: one process {best_one:.1f} s, campaign {best_camp:.1f} s: speed-up {best_one / best_camp:.2f}x "
          f"(verdicts identical: {sorted(set(v1.values()))})")


if __name__ == "__main__":
    main()
