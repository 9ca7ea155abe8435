"""``gse campaign`` on real parts: logs simulated by the replay package with known faults, a real Dask
``LocalCluster`` of two worker processes (one, shared by the module), a separately started ``dask scheduler`` with two
``dask worker`` processes (tests/dask_cluster.py), one of which is killed mid-campaign, and ``gse campaign`` as a
process of its own. Each table row is checked against the log's summary.json and, for a few logs, against ``gse
analyze`` of that log run on its own."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from dask_cluster import external_cluster
from gse.cli import campaign as C
from gse.cli.commands import analyze_file, analysis_config, main as gse_main
from replay.payload import simulate
from replay.recordings import write_can, write_tlog
from replay.scenario import load_scenario

#: (scenario, payload seconds): every bundled scenario whose fault shows within its first tens of seconds
SCENARIOS = [("static", 30), ("spin_40rpm", 30), ("gyro_bias_step", 40), ("onboard_bias_sign", 45),
             ("onboard_bit_flip", 40), ("covariance_blowup", 45), ("gyro_stuck", 45), ("onboard_wrong_dt", 40),
             ("onboard_skip_acs", 45), ("onboard_state_nan", 40), ("acs_outage", 40)]
#: the same on CAN (file name, scenario, payload seconds, seed)
CAN = [("static-2.log", "static", 30, 2), ("static-3.asc", "static", 30, 3), ("spin-2.blf", "spin_40rpm", 30, 2),
       ("bias_step-2.log", "gyro_bias_step", 40, 2), ("cov_blowup-2.asc", "covariance_blowup", 45, 2)]


def _scenario(name: str, seconds: float):
    return dataclasses.replace(load_scenario(name), duration_s=float(seconds))


def _write(path: Path, name: str, seconds: float, seed: int = 1) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    (write_tlog if path.suffix == ".tlog" else write_can)(path, simulate(_scenario(name, seconds), seed))


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> dict:
    """22 logs in subdirectories (and a README that is no log), plus 3 more in ``extra`` for the incremental
    re-run; ``expect``: log (relative to the archive) -> the scenario's expectation."""
    root = tmp_path_factory.mktemp("archive")
    a = root / "archive"
    expect = {}
    for name, seconds in SCENARIOS:
        _write(a / "tlog" / f"{name}.tlog", name, seconds)
        expect[f"tlog/{name}.tlog"] = load_scenario(name).sections["expect"]
    for file, name, seconds, seed in CAN:
        _write(a / "can" / file, name, seconds, seed)
        expect[f"can/{file}"] = load_scenario(name).sections["expect"]
    odd = a / "odd"
    odd.mkdir()
    good = (a / "tlog" / "spin_40rpm.tlog").read_bytes()
    bad = bytearray(good)
    for k in range(40):  # a noisy line: 40 flipped bits spread over the pass
        bad[1000 + k * (len(bad) - 2000) // 40] ^= 0x10
    (odd / "corrupt.tlog").write_bytes(bytes(bad))
    (odd / "truncated.tlog").write_bytes((a / "tlog" / "static.tlog").read_bytes()[: int(len(good) * 0.6) + 7])
    (odd / "garbage.tlog").write_bytes(os.urandom(6000))
    (odd / "empty.log").write_bytes(b"")
    (odd / "notmcap.mcap").write_bytes(b"this is not an MCAP file\n" * 20)
    (a / "README.txt").write_text("not a log\n")
    # a gse run.mcap (the station's log of a CAN pass, with its recorded configuration)
    (a / "mcap").mkdir()
    can = root / "bench.log"
    _write(can, "static", 30, 7)
    analyze_file(str(can), root / "bench_run", analysis_config(str(can), None), write_report=False)
    shutil.copy(root / "bench_run" / "run.mcap", a / "mcap" / "bench.mcap")
    extra = root / "extra"
    _write(extra / "static-4.tlog", "static", 30, 4)
    _write(extra / "static-5.tlog", "static", 30, 5)
    _write(extra / "bias_step-3.blf", "gyro_bias_step", 40, 3)
    logs = sorted(str(p.relative_to(a)) for p in a.rglob("*") if p.is_file() and p.suffix != ".txt")
    assert len(logs) == 22
    return {"root": root, "dir": a, "logs": logs, "expect": expect, "extra": extra}


@pytest.fixture(scope="module")
def client():
    """One LocalCluster of 2 single-threaded worker processes for the module: the campaign's own
    (``gse.cli.campaign.local_cluster``)."""
    from distributed import Client

    with C.local_cluster(2) as cluster, Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def first(archive, client, tmp_path_factory):
    """The archive's campaign (no per-log report: the tables and summaries are what is checked)."""
    out = tmp_path_factory.mktemp("first") / "camp"
    res = C.run_campaign([str(archive["dir"])], out, client=client, quiet=True, write_report=False)
    return res


def _rel(archive, row) -> str:
    return str(Path(row["path"]).relative_to(archive["dir"]))


def _without_run(summary: dict) -> dict:
    """A summary without what differs between two analyses of one file: the wall clock and the output paths."""
    return {k: v for k, v in summary.items() if k not in ("wall_clock", "outputs")}


def test_every_log_is_one_row_with_its_analysis(archive, first, client):
    rows = first.rows
    assert sorted(_rel(archive, r) for r in rows) == archive["logs"]  # each log once; README.txt is no log
    assert first.totals["logs"] == 22 and first.totals["reused"] == 0 and first.totals["analysed"] == 22
    assert first.cluster["tasks"] == 22 and first.cluster["workers"] == 2
    by = {_rel(archive, r): r for r in rows}
    for rel, exp in archive["expect"].items():  # the known faults: the scenario's verdict and flags
        r = by[rel]
        raised = {n for n in C.TABLE_FLAGS if r[f"{n}_raises"]}
        assert r["verdict"] == exp["verdict"] and set(exp["flags"]) <= raised, (rel, r["verdict"], r["flags"])
        assert not raised & set(exp.get("absent", ())), (rel, r["flags"])
    assert by["odd/garbage.tlog"]["verdict"] == "inconclusive" and "no_telemetry" in by["odd/garbage.tlog"][
        "verdict_reasons"]
    assert by["odd/empty.log"]["verdict"] == "inconclusive"
    assert by["odd/truncated.tlog"]["input_truncated"] is True
    assert by["odd/corrupt.tlog"]["crc_failures"] > 0 and by["odd/corrupt.tlog"]["lost_packets"] > 0
    err = by["odd/notmcap.mcap"]
    assert err["verdict"] == "error" and err["exit_code"] == 2 and "MCAP" in err["error"] and err["dir"] is None
    assert first.totals == {"logs": 22, "pass": 9, "fail": 10, "inconclusive": 2, "error": 1, "reused": 0,
                            "analysed": 22}
    assert first.exit_code == 1
    # every other row is its own summary.json (written by the worker) and run.mcap, field by field
    logs_dir = first.out / C.LOGS_DIR
    assert sorted(p.name for p in logs_dir.iterdir()) == sorted(r["dir"].split("/")[1] for r in rows if r["dir"])
    for r in rows:
        if r["verdict"] == "error":
            continue
        d = first.out / r["dir"]
        s = json.loads((d / "summary.json").read_text())
        assert s["outputs"]["summary"] == str((d / "summary.json").resolve())  # renamed into place: paths say so
        assert r == C.row_of(r["path"], r["key"], r["dir"], s, d / "run.mcap", reused=False)
        assert r["verdict"] == s["verdict"] and r["n_gyro"] == s["counts"].get("gyro", 0)
        assert r["flag_raises"] == len(s["flags"]) and r["raw_units"] == s["raw_units"]
        assert r["key"].startswith(r["dir"].rsplit("-", 1)[1]) and len(r["key"]) == 64
        if r["n_estimate"]:
            assert r["onboard_bias_x_dps"] is not None and r["reference_bias_z_dps"] is not None
            assert r["start_utc"].startswith("2026-01-01T") and r["t_last_s"] > 15
    # the trend report and the tables
    html = (first.out / "campaign.html").read_text()
    assert html.count("<tr>") == 23 and html.count("data:image/png;base64,") == 3
    assert html.count("<span class='verdict small unknown'>error</span>") == 1  # the error row, grey


def test_rows_are_what_gse_analyze_gives_on_its_own(archive, first, tmp_path):
    by = {_rel(archive, r): r for r in first.rows}
    for k, rel in enumerate(["tlog/gyro_bias_step.tlog", "can/static-3.asc", "odd/garbage.tlog", "odd/corrupt.tlog",
                             "mcap/bench.mcap", "odd/notmcap.mcap"]):
        path = str(archive["dir"] / rel)
        out = tmp_path / f"a{k}"
        code = gse_main(["analyze", path, "--out", str(out), "--quiet", "--no-report"])
        r = by[rel]
        assert code == (r["exit_code"] if r["exit_code"] is not None else -1), rel
        if r["verdict"] == "error":
            assert code == 2 and not (out / "summary.json").exists()
            continue
        s = json.loads((out / "summary.json").read_text())
        mine = json.loads((first.out / r["dir"] / "summary.json").read_text())
        assert _without_run(mine) == _without_run(s), rel  # the same analysis, field for field
        assert r["verdict"] == s["verdict"] and r["data_verdict"] == s["data_verdict"]
        first_raise = {}
        for f in s["flags"]:
            first_raise.setdefault(f["name"], f["raised_s"])
        for n in C.TABLE_FLAGS:
            assert r[f"{n}_first_s"] == first_raise.get(n)
            assert r[f"{n}_raises"] == sum(f["name"] == n for f in s["flags"])
        assert {k: r[f"n_{k}"] for k in ("gyro", "acs_attitude", "estimate", "status")} == {
            k: s["counts"].get(k, 0) for k in ("gyro", "acs_attitude", "estimate", "status")}
        for k in ("lost_packets", "crc_failures", "bytes_skipped"):
            assert r[k] == s["link"][k]


def test_tables_read_back_equal(first):
    pq = pd.read_parquet(first.out / "campaign.parquet")
    csv = C.read_csv(first.out / "campaign.csv")
    pd.testing.assert_frame_equal(pq, csv)
    assert list(pq.columns) == list(C.COLUMNS) and len(pq) == 22
    pd.testing.assert_frame_equal(pq, C.frame(first.rows))
    doc = json.loads((first.out / "campaign.json").read_text())
    assert doc["gse_campaign"] == C.FORMAT and doc["totals"] == first.totals and doc["exit_code"] == 1
    assert [r["path"] for r in doc["rows"]] == list(pq["path"])
    pd.testing.assert_frame_equal(C.frame(doc["rows"]), pq)
    assert doc["station"]["hash"] == C.station_version()["hash"]


def test_rerun_analyses_only_new_logs_and_a_new_config_all(archive, client, tmp_path):
    out = tmp_path / "camp"
    logs = sorted(str(p) for p in (archive["dir"] / "tlog").glob("*.tlog"))[:6]
    a = C.run_campaign(logs, out, client=client, quiet=True, write_report=False)
    assert (a.totals["analysed"], a.totals["reused"], a.cluster["tasks"]) == (6, 0, 6)
    more = logs + [str(archive["extra"])]  # a directory: its three logs
    b = C.run_campaign(more, out, client=client, quiet=True, write_report=False)
    assert (b.totals["logs"], b.totals["analysed"], b.totals["reused"], b.cluster["tasks"]) == (9, 3, 6, 3)
    old = {r["path"]: r for r in a.rows}
    for r in b.rows:
        if r["path"] in old:
            assert r["reused"] and r == dict(old[r["path"]], reused=True)
    assert len(list((out / C.LOGS_DIR).iterdir())) == 9
    # nothing new: no cluster at all
    c = C.run_campaign(more, out, client=None, quiet=True, write_report=False)
    assert (c.totals["analysed"], c.totals["reused"], c.cluster["tasks"]) == (0, 9, 0) and "workers" not in c.cluster
    # another configuration: every log again, into new key directories (the old ones are kept)
    cfg = tmp_path / "station.toml"
    cfg.write_text("[monitor.gyro_fault]\nthreshold = 30.0\n")
    d = C.run_campaign(more, out, client=client, quiet=True, write_report=False, config_path=str(cfg))
    assert (d.totals["analysed"], d.totals["reused"]) == (9, 0)
    assert {r["key"] for r in d.rows}.isdisjoint(r["key"] for r in b.rows)
    assert len(list((out / C.LOGS_DIR).iterdir())) == 18
    s = json.loads((out / d.rows[0]["dir"] / "summary.json").read_text())
    assert s["thresholds"]["gyro_fault"]["threshold"] == 30.0
    # the same content under another name is one more row, analysed once per directory name
    twin = tmp_path / "twin"
    twin.mkdir()
    shutil.copy(logs[0], twin / Path(logs[0]).name)
    e = C.run_campaign(more + [str(twin)], out, client=client, quiet=True, write_report=False, config_path=str(cfg))
    assert (e.totals["logs"], e.totals["analysed"], e.totals["reused"]) == (10, 0, 10)
    same = [r for r in e.rows if Path(r["path"]).name == Path(logs[0]).name]
    assert len(same) == 2 and same[0]["dir"] == same[1]["dir"]


def test_exit_codes_and_usage(archive, client, tmp_path):
    a = archive["dir"]

    def run(logs, name, **kw):
        return C.run_campaign([str(a / x) for x in logs], tmp_path / name, client=client, quiet=True,
                              write_report=False, **kw)

    assert run(["tlog/static.tlog", "can/static-2.log"], "pass").exit_code == 0
    assert run(["tlog/static.tlog", "odd/garbage.tlog"], "inconclusive").exit_code == 3
    assert run(["tlog/static.tlog", "odd/garbage.tlog", "tlog/gyro_bias_step.tlog"], "fail").exit_code == 1
    # bad usage: exit 2 from the command line, with one line on stderr
    full = tmp_path / "full"
    full.mkdir()
    (full / "mine.txt").write_text("someone else's file\n")
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[monitor]\nno_such_key = 1\n")
    static = str(a / "tlog" / "static.tlog")
    for argv in (["campaign", str(tmp_path / "nothing-here"), "--out", str(tmp_path / "u1")],
                 ["campaign", str(a / "*.nope"), "--out", str(tmp_path / "u2")],
                 ["campaign", static, "--out", str(full)],
                 ["campaign", static, "--out", str(tmp_path / "u3"), "--config", str(cfg)],
                 ["campaign", static, "--out", str(tmp_path / "u4"), "--workers", "0"],
                 ["campaign", static, "--out", str(tmp_path / "u5"), "--workers", "2", "--scheduler", "tcp://x:1"],
                 ["campaign", static, "--out", static]):
        assert gse_main(argv) == 2, argv
    assert not (full / C.MARKER).exists() and sorted(os.listdir(full)) == ["mine.txt"]
    # --force writes into it (nothing of it removed); from then on it is a campaign's directory. A log that cannot
    # be analysed fails the campaign (exit 1) even when all the others pass
    res = C.run_campaign([static, str(a / "odd" / "notmcap.mcap")], full, client=client, quiet=True,
                         write_report=False, force=True)
    assert res.exit_code == 1 and res.totals["pass"] == 1 and res.totals["error"] == 1
    assert (full / "mine.txt").exists() and (full / C.MARKER).exists()
    res = C.run_campaign([static], full, client=client, quiet=True, write_report=False)
    assert res.exit_code == 0 and res.totals["reused"] == 1 and res.cluster["tasks"] == 0


def test_workers_share_the_compile_cache_and_prepare_once(client, first):
    from decoders.compile_cache import cache_dir

    envs = client.run(lambda: __import__("os").environ.get("NUMBA_CACHE_DIR"))
    assert len(envs) == 2 and set(envs.values()) == {str(cache_dir())}
    assert set(client.run(lambda: __import__("gse.cli.startup", fromlist=["x"])._done).values()) == {True}
    assert first.cluster["worker_processes"] == 2  # both worked, each prepared once (prepare() is idempotent)


def test_a_finished_directory_is_kept_and_a_twin_attempt_uses_it(archive, tmp_path):
    """What a task rerun after a worker death finds: the directory its first attempt renamed into place."""
    from gse.station.config import StationConfig

    logs = tmp_path / "logs"
    logs.mkdir()
    path = str(archive["dir"] / "tlog" / "static.tlog")
    job = C.Job(path=path, key="k" * 64, dir_name="static-kkkk", logs_dir=str(logs), config=StationConfig(),
                version_hash=C.station_version()["hash"], write_report=False)
    r1 = C.analyse(job)["row"]
    done = logs / "static-kkkk"
    stamp = (done / "summary.json").stat().st_mtime_ns
    r2 = C.analyse(job)["row"]
    assert r1 == r2 and (done / "summary.json").stat().st_mtime_ns == stamp  # not analysed again
    assert sorted(p.name for p in logs.iterdir()) == ["static-kkkk"]  # no temporary directory left
    other = tmp_path / "other"
    shutil.copytree(done, other)
    C._install(other, done, write_report=False)  # a twin attempt that finished second: dropped
    assert not other.exists() and (done / "summary.json").stat().st_mtime_ns == stamp
    stale = C.Job(**dict(vars(job), version_hash="0" * 64))
    assert "version differs" in C.analyse(stale)["row"]["error"]


def test_the_command_on_its_own_local_cluster(archive, tmp_path):
    a = archive["dir"]
    out = tmp_path / "camp"
    logs = [str(a / "tlog" / "gyro_bias_step.tlog"), str(a / "can" / "static-3.asc"), str(a / "odd" / "garbage.tlog")]
    cmd = [sys.executable, "-m", "gse.cli", "campaign", *logs, "--out", str(out), "--workers", "2", "--no-report"]
    env = dict(os.environ, COLUMNS="200")
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 1, p.stderr
    assert "campaign 3 logs: 1 pass, 1 fail, 1 inconclusive, 0 error; 0 reused, 3 analysed on 2 workers" in p.stdout
    assert "analysing 3 logs on 2 local workers" in p.stderr and "dashboard" not in p.stderr.lower()  # no bokeh
    assert "gyro_bias_step.tlog: GYRO_FAULT 30.5 s" in p.stdout and "garbage.tlog: no_telemetry" in p.stdout
    assert p.stdout.rstrip().splitlines()[-1].startswith(f"outputs: {out}/campaign.html, ")
    for name in ("campaign.html", "campaign.parquet", "campaign.csv", "campaign.json"):
        assert (out / name).is_file()
    dirs = sorted((out / C.LOGS_DIR).iterdir())
    assert len(dirs) == 3 and all((d / "run.mcap").is_file() and not (d / "report.html").exists() for d in dirs)
    # again: everything reused, no cluster started
    p2 = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert p2.returncode == 1 and "3 reused, 0 analysed" in p2.stdout and "analysing" not in p2.stderr, p2.stderr


def test_a_separate_scheduler_and_a_worker_killed_mid_campaign(archive, first, tmp_path):
    """A campaign on a cluster joined at its scheduler's address, whose worker busy with a log is killed (its
    nanny and worker process, SIGKILL) once another log is done: every log ends up once in the table, analysed,
    and the rows are the local cluster's."""
    from distributed import Client

    logs = sorted(str(p) for p in (archive["dir"] / "tlog").glob("*.tlog"))[:5]
    out = tmp_path / "killed"
    box = {}
    with external_cluster(tmp_path, workers=2) as (address, procs):
        def campaign():
            try:
                box["res"] = C.run_campaign(logs, out, scheduler=address, quiet=True)
            except BaseException as e:  # noqa: BLE001 - said by the assertion below
                box["error"] = e

        t = threading.Thread(target=campaign)
        t.start()
        with Client(address) as watch:
            names = {w: i["name"] for w, i in watch.scheduler_info(n_workers=-1)["workers"].items()}
            victim = None
            deadline = time.monotonic() + 120
            while victim is None and time.monotonic() < deadline and t.is_alive():
                logs_dir = out / C.LOGS_DIR
                done = [d for d in logs_dir.iterdir() if not d.name.startswith(".")] if logs_dir.is_dir() else []
                busy = {w: ks for w, ks in watch.processing().items() if ks}
                if done and busy:
                    w, keys = next(iter(busy.items()))
                    victim = (names[w], list(keys))
                    os.killpg(procs[int(names[w][1:])].pid, signal.SIGKILL)
                time.sleep(0.02)
        t.join(300)
    assert "error" not in box, box.get("error")
    res = box["res"]
    assert victim is not None, ("the campaign ended before a worker could be killed", res.totals,
                                [r["error"] for r in res.rows])
    assert res.cluster["scheduler"] == address and res.cluster["workers"] == 2
    assert sorted(r["path"] for r in res.rows) == sorted(logs)  # every log exactly once
    assert res.totals["error"] == 0, [r["error"] for r in res.rows if r["error"]]
    kept = sorted(p.name for p in (out / C.LOGS_DIR).iterdir())
    assert kept == sorted(r["dir"].split("/")[1] for r in res.rows)  # one directory each, no half or temporary one
    for r in res.rows:
        assert C.complete(out / r["dir"]) is not None  # run.mcap, summary.json, report.html
    assert (out / "campaign.html").read_text().count("/report.html'>report</a>") == len(logs)
    killed = {k.split("gse-analyse-")[1].rsplit("-", 1)[0] for k in victim[1]}
    assert killed <= set(kept)  # what the killed worker held was analysed again, elsewhere
    local = {r["path"]: r for r in first.rows}
    for r in res.rows:  # the same rows as on the local cluster (keys too: same content, station, configuration)
        assert {k: v for k, v in r.items() if k != "elapsed_s"} == {k: v for k, v in local[r["path"]].items()
                                                                    if k != "elapsed_s"}
