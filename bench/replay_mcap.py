"""``gse analyze`` of a gse MCAP log (the CI replay of a recorded run): block path vs the per-item station.

Makes (once, kept in ``--data-dir``) the 1-hour ``static`` ``.tlog`` of ``bench/analyze.py`` and the station's own
``run.mcap`` of it, then analyses that MCAP log, each run in a fresh subprocess, interleaved ``--rounds`` times:

- ``block``: what ``gse analyze run.mcap`` opens (``gse.recording.mcap_source.open_mcap``: the raw channel re-decoded a batch
  at a time as one stream) through the block station, with the chunk writer thread;
- ``per-item``: ``McapRawSource`` (one raw unit at a time) and ``block=False``: the reference.

Both must give the same summary. Prints raw units/s (wall clock) of each, best round, and the ratio.

Usage: ``python bench/replay_mcap.py [--data-dir DIR] [--rounds 2]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))


def child(kind: str, path: str) -> None:
    from gse.station.config import StationConfig
    from gse.recording.mcap_source import McapRawSource, open_mcap
    from gse.cli.run import run_station

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        src = open_mcap(path) if kind == "block" else McapRawSource(path)
        res = run_station(src, os.path.join(tmp, "out"), StationConfig(), write_report=False,
                          block=kind == "block")
        dt = time.perf_counter() - t
    s = res.summary
    print(json.dumps({"units": s["raw_units"], "seconds": dt, "verdict": s["verdict"], "counts": s["counts"],
                      "flags": s["flags"], "block_path": s.get("block_path")}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", default=os.path.join(HERE, "results"))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--child", nargs=2, metavar=("KIND", "FILE"))
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    os.makedirs(args.data_dir, exist_ok=True)
    tlog = os.path.join(args.data_dir, "static_1h.tlog")
    if not os.path.exists(tlog):
        subprocess.run([sys.executable, os.path.join(HERE, "analyze.py"), "--hours", "1", "--data-dir",
                        args.data_dir, "--make-only"], check=True)
    mcap = os.path.join(args.data_dir, "static_1h_run.mcap")
    if not os.path.exists(mcap):
        from decoders.links import open_source
        from gse.station.config import StationConfig
        from gse.cli.run import run_station

        with tempfile.TemporaryDirectory() as tmp:
            run_station(open_source(tlog), os.path.join(tmp, "o"), StationConfig(), write_report=False)
            os.replace(os.path.join(tmp, "o", "run.mcap"), mcap)
    best: dict = {}
    last: dict = {}
    for r in range(args.rounds):
        for kind in ("block", "per-item"):
            out = subprocess.run([sys.executable, __file__, "--child", kind, mcap], check=True, capture_output=True,
                                 text=True).stdout
            d = json.loads(out.strip().splitlines()[-1])
            rate = d["units"] / d["seconds"]
            print(f"round {r + 1}: {kind:8s} {rate:10,.0f} raw units/s ({d['units']:,} in {d['seconds']:.1f} s)",
                  flush=True)
            best[kind] = max(best.get(kind, 0.0), rate)
            last[kind] = {k: d[k] for k in ("units", "verdict", "counts", "flags")}
    assert last["block"] == last["per-item"], "the two paths disagree"
    print(f"gse analyze of the 1-h station log ({last['block']['units']:,} raw units), best of {args.rounds}:")
    print(f"  peer: per-item station {best['per-item']:10,.0f} raw units/s")
    print(f"  ours: block station    {best['block']:10,.0f} raw units/s   ratio {best['block'] / best['per-item']:.2f}")


if __name__ == "__main__":
    main()
