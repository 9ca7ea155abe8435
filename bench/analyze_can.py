"""End-to-end ``gse analyze`` of a candump ``.log`` against python-can + cantools alone (issue 14: CAN through the
block station).

Makes (once, kept in ``--data-dir``) a ``.log`` of the ``static`` scenario with the simulated payload (``--hours``
of it; two frames per estimate), then, each in a fresh subprocess:

- ``peer``: python-can's ``CanutilsLogReader`` over the file and cantools' ``decode_message`` of every frame with
  our DBC — reading and decoding only, no pairing, no validation, no station;
- ``gse analyze``: ``gse.cli.run.run_station`` on the source ``gse analyze`` opens (``BulkCanFileSource``): the
  full pipeline, report off, the block station (the kernel takes the CAN decoder's blocks);
- ``per-item``: the same with ``block=False``: one ``Station.process`` per frame.

Frames/s over wall clock; ratios against the peer in the same run. Usage:
``python bench/analyze_can.py [--hours 0.5] [--rounds 2]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))


def make_log(path: str, hours: float) -> None:
    from replay.payload import simulate
    from replay.recordings import write_can
    from replay.scenario import load_scenario

    scn = dataclasses.replace(load_scenario("static"), duration_s=hours * 3600.0)
    part = path[:-4] + ".part.log"
    write_can(part, simulate(scn))
    os.replace(part, path)


def child_peer(path: str) -> dict:
    import can

    from decoders.bulk_can import load_database

    db = load_database()
    t0 = time.perf_counter()
    n = 0
    for msg in can.CanutilsLogReader(path):
        try:
            db.decode_message(msg.arbitration_id, msg.data)
        except Exception:  # noqa: BLE001 - an unknown id: skipped, as a reader would
            pass
        n += 1
    return {"frames": n, "seconds": time.perf_counter() - t0}


def child_station(path: str, per_item: bool) -> dict:
    from decoders.links import open_source
    from gse.cli.run import run_station
    from gse.station.config import StationConfig

    with tempfile.TemporaryDirectory() as out:
        src = open_source(path)
        t0 = time.perf_counter()
        res = run_station(src, os.path.join(out, "run"), StationConfig(), source_desc=path, write_report=False,
                          block=not per_item)
        dt = time.perf_counter() - t0
    s = res.summary
    return {"frames": s["raw_units"], "seconds": dt, "verdict": s["verdict"], "block_path": s.get("block_path")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=0.5)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--data-dir", default=os.path.join(HERE, "results"))
    ap.add_argument("--child", nargs=2, metavar=("KIND", "FILE"))
    a = ap.parse_args()
    if a.child:
        kind, path = a.child
        r = child_peer(path) if kind == "peer" else child_station(path, kind == "per-item")
        print(json.dumps(r))
        return
    os.makedirs(a.data_dir, exist_ok=True)
    path = os.path.join(a.data_dir, f"static_{a.hours:g}h.log")
    if not os.path.exists(path):
        make_log(path, a.hours)
    best: dict = {}
    for _ in range(a.rounds):  # side by side, alternating: the machine is shared
        for kind in ("peer", "station", "per-item"):
            r = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", kind, path],
                               capture_output=True, text=True, check=True)
            res = json.loads(r.stdout.strip().splitlines()[-1])
            if kind not in best or res["seconds"] < best[kind]["seconds"]:
                best[kind] = res
    peer = best["peer"]["frames"] / best["peer"]["seconds"]
    for kind, r in best.items():
        rate = r["frames"] / r["seconds"]
        print(f"{kind:9s} {r['frames']:9d} frames {r['seconds']:7.2f} s {rate:10.0f} frames/s "
              f"{rate / peer:5.2f}x peer  {r.get('block_path') or ''}")


if __name__ == "__main__":
    main()
