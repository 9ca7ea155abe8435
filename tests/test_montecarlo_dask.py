"""Distributed Monte Carlo (issue 17): the study in fixed-size chunks with SeedSequence seeds, combined in chunk
order, gives the same summary bit for bit in one process, on a LocalCluster of 1, 2 and 4 worker processes and on a
separately started ``dask scheduler`` with two ``dask worker`` processes; parameter sweeps (one summary per point,
sweep.json, sweep.png) move the steady attitude error the way Farrenkopf's closed form says.

Real parts: distributed's LocalCluster and Client, the ``dask`` command line (tests/dask_cluster.py), the CLI.
Studies are short (10 s of the static scenario, 100 runs in chunks of 20) so that the clusters' start-up dominates.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from dask_cluster import external_cluster
from gse.cli.commands import main
from gse.estimation.steady_state import farrenkopf
from replay import montecarlo as mc
from replay import montecarlo_dask as mcd
from replay.scenario import ScenarioError, load_scenario

RUNS, CHUNK, SEED = 100, 20, 2024
ARRAYS = ("t", "acs_mask", "rms_att", "rms_bias", "sigma_att", "sigma_bias", "nees", "nees_att", "kept_att",
          "kept_bias", "kept_dq")


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory):
    """static.toml with a 10 s run, as a file (a sweep re-reads the scenario's file)."""
    text = load_scenario("static").path.read_text()
    assert "duration_s = 100.0" in text
    p = tmp_path_factory.mktemp("scn") / "static_short.toml"
    p.write_text(text.replace("duration_s = 100.0", "duration_s = 10.0"))
    return p


@pytest.fixture(scope="module")
def in_process(short_scenario):
    return mc.run_study(load_scenario(str(short_scenario)), RUNS, seed=SEED, chunk=CHUNK)


def _same(a: mc.StudyResult, b: mc.StudyResult) -> None:
    assert a.summary == b.summary  # every float equal, not close
    for k in ARRAYS:
        x, y = getattr(a, k), getattr(b, k)
        assert x.shape == y.shape and np.array_equal(x, y), k


def _summary(path) -> dict:
    s = json.loads(path.read_text())
    s.pop("outputs")
    return s


# ------------------------------------------------------------------------------------------- chunks and seeds
def test_chunks_have_a_fixed_size_and_spawned_seeds(short_scenario, capsys):
    scn = load_scenario(str(short_scenario))
    plan = mc.plan_study(scn, 110, seed=5, chunk=20)
    assert [t.runs for t in plan.tasks] == [20] * 5 + [10]
    assert [t.keep for t in plan.tasks] == [20, 20, 10, 0, 0, 0]  # the first KEEP_RUNS runs are kept
    spawned = np.random.SeedSequence(5).spawn(6)
    for t, ss in zip(plan.tasks, spawned):
        assert t.seed_seq.entropy == ss.entropy and t.seed_seq.spawn_key == ss.spawn_key
    # the default chunk size is the one the help text names
    with pytest.raises(SystemExit):
        main(["montecarlo", "--help"])
    assert f"(default {mc.CHUNK_RUNS})" in " ".join(capsys.readouterr().out.split())


def test_totals_add_in_chunk_order_only(short_scenario):
    scn = dataclasses.replace(load_scenario(str(short_scenario)), duration_s=1.0)
    plan = mc.plan_study(scn, 4, seed=1, chunk=2)
    c0, c1 = (mc.run_chunk(scn, t) for t in plan.tasks)
    acc = plan.totals()
    with pytest.raises(ValueError, match="out of order"):
        acc.add(c1)
    acc.add(c0)
    with pytest.raises(ValueError, match="1 of 2 chunks"):
        acc.result()
    acc.add(c1)
    assert acc.result().summary["runs"] == 4


def test_in_process_study_is_the_chunked_one(in_process, short_scenario):
    """run_study is combine(run_chunk(...) for each chunk); the NEES is the mean over all runs of the chunks'."""
    scn = load_scenario(str(short_scenario))
    plan = mc.plan_study(scn, RUNS, seed=SEED, chunk=CHUNK)
    chunks = [mc.run_chunk(scn, t) for t in plan.tasks]
    acc = plan.totals()
    for c in chunks:
        acc.add(c)
    _same(acc.result(), in_process)
    nees = sum(c.nees_sum for c in chunks) / RUNS
    np.testing.assert_allclose(in_process.nees, nees, rtol=1e-14)
    assert in_process.summary["chunk_runs"] == CHUNK and in_process.summary["chunks"] == RUNS // CHUNK
    assert in_process.kept_att.shape[0] == mc.KEEP_RUNS
    # another chunk size is another study (other draws), as another seed would be
    other = mc.run_study(scn, RUNS, seed=SEED, chunk=25)
    assert other.summary["nees_mean"] != in_process.summary["nees_mean"]


# ----------------------------------------------------------------------------------------------- clusters
def test_local_cluster_of_1_2_and_4_workers_gives_the_same_study(in_process, short_scenario):
    from distributed import get_task_stream

    scn = load_scenario(str(short_scenario))
    plan = mc.plan_study(scn, RUNS, seed=SEED, chunk=CHUNK)
    with mcd.connect(workers=1) as client:
        for n in (1, 2, 4):
            if n > 1:
                client.cluster.scale(n)  # the workers that join are warmed up by the plugin too
                client.wait_for_workers(n, timeout=120)
            assert len(client.scheduler_info()["workers"]) == n
            with get_task_stream(client) as ts:
                res = mcd.run_plans(client, [plan], progress_bar=(n == 2))[0]
            _same(res, in_process)
            ran_on = {t["worker"] for t in ts.data if t["key"].startswith("montecarlo_chunk")}
            assert 1 <= len(ran_on) <= n
            if n == 4:
                assert len(ran_on) >= 2, ran_on  # the chunks did go to more than one worker


def test_cli_workers_equals_in_process_run(tmp_path, short_scenario):
    """The command line's two paths (``--workers``: a LocalCluster it starts and stops; one worker here, the
    number of workers is the test above's) write the same summary.json."""
    base = ["montecarlo", str(short_scenario), "--runs", "60", "--chunk", "25", "--seed", "3", "--no-plots",
            "--quiet"]
    assert main(base + ["--out", str(tmp_path / "here")]) == 0
    assert main(base + ["--workers", "1", "--out", str(tmp_path / "cluster")]) == 0
    here, cluster = _summary(tmp_path / "here" / "summary.json"), _summary(tmp_path / "cluster" / "summary.json")
    assert here == cluster and here["runs"] == 60 and here["chunks"] == 3 and here["verdict"] == "pass"


def test_external_scheduler_gives_the_same_study(tmp_path, in_process, short_scenario, capsys):
    with external_cluster(tmp_path, workers=2) as (address, _procs):
        rc = main(["montecarlo", str(short_scenario), "--runs", str(RUNS), "--chunk", str(CHUNK), "--seed",
                   str(SEED), "--scheduler", address, "--no-plots", "--out", str(tmp_path / "ext")])
    err = capsys.readouterr().err
    assert f"2 Dask workers at {address}" in err and "no dashboard" in err  # the test cluster runs none
    s = _summary(tmp_path / "ext" / "summary.json")
    assert rc == (0 if s["verdict"] == "pass" else 1)
    expected = json.loads(json.dumps(dict(in_process.summary, checks=s["checks"], verdict=s["verdict"])))
    assert s == expected


def test_unreachable_scheduler_is_a_usage_error(tmp_path, capsys):
    import socket

    import dask

    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):  # Dask's own setting; 30 s by default
        rc = main(["montecarlo", "static", "--runs", "2", "--scheduler", f"tcp://127.0.0.1:{port}", "--out",
                   str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "cannot connect to the Dask scheduler" in err[0]


# ------------------------------------------------------------------------------------------------- sweeps
def test_sweep_of_gyro_noise_follows_farrenkopf(tmp_path, short_scenario):
    """Three points of gyro noise: one summary each, sweep.json, sweep.png; the steady attitude RMS (second half,
    after the updates, pooled over the axes) within 3 sampling σ of Farrenkopf's closed form at each point and
    growing with the noise as it does. The RMS over N runs × 3 axes has a relative σ of at most 1/√(6N) (the
    instants of one run counted as one sample: conservative)."""
    text = short_scenario.read_text().replace("duration_s = 10.0", "duration_s = 30.0")
    scn_path = tmp_path / "static_30s.toml"
    scn_path.write_text(text)
    runs, noises = 50, (1, 3, 9)
    out = tmp_path / "sweep"
    rc = main(["montecarlo", str(scn_path), "--runs", str(runs), "--sweep",
               "gyro.noise_dps=" + ",".join(map(str, noises)), "--out", str(out), "--quiet"])
    sweep = json.loads((out / "sweep.json").read_text())
    assert rc == (0 if sweep["verdict"] == "pass" else 1)
    assert sweep["keys"] == ["gyro.noise_dps"] and len(sweep["points"]) == 3
    assert (out / "sweep.png").stat().st_size > 20_000
    tol = 3.0 / math.sqrt(6 * runs)
    measured = []
    for i, (noise, row) in enumerate(zip(noises, sweep["points"])):
        s = json.loads((out / "points" / str(i) / "summary.json").read_text())
        assert s["sweep_point"] == {"gyro.noise_dps": noise} and row["values"] == s["sweep_point"]
        assert (out / "points" / str(i) / "attitude_error.png").exists()
        sv, su = (np.asarray(s["params"][k]) for k in ("sigma_v", "sigma_u"))
        # the point's noise went into the study: σ_v = noise·√dt per sensor, × √(3/4) per body axis after W⁺
        np.testing.assert_allclose(sv, math.radians(noise) * math.sqrt(0.1) * math.sqrt(0.75), rtol=1e-12)
        theory = math.sqrt(np.mean([math.degrees(farrenkopf(a, v, u, 1.0).attitude_sigma_post) ** 2
                                    for a, v, u in zip(s["params"]["acs_sigma_rad"], sv, su)]))
        assert row["farrenkopf_attitude_pooled_deg"] == pytest.approx(theory, rel=1e-12)
        assert abs(row["attitude_rms_pooled_deg"] / theory - 1.0) < tol, (noise, row["attitude_rms_pooled_deg"])
        measured.append(row["attitude_rms_pooled_deg"])
        lo, hi = s["nees_bounds_95"]
        assert row["verdict"] == ("pass" if lo <= s["nees_mean"] <= hi else "fail")
    assert measured[0] < measured[1] < measured[2]


def test_sweep_file_is_a_grid_and_bad_keys_exit_2(tmp_path, short_scenario, capsys):
    f = tmp_path / "grid.toml"
    f.write_text('[gyro]\nnoise_dps = [1, 2]\n\n[acs]\nrate_hz = [1.0, 2.0]\n')
    axes = mc.load_sweep_file(f)
    assert axes == {"gyro.noise_dps": [1, 2], "acs.rate_hz": [1.0, 2.0]}
    assert mc.sweep_points(axes) == [{"gyro.noise_dps": 1, "acs.rate_hz": 1.0}, {"gyro.noise_dps": 1, "acs.rate_hz": 2.0},
                                     {"gyro.noise_dps": 2, "acs.rate_hz": 1.0}, {"gyro.noise_dps": 2, "acs.rate_hz": 2.0}]
    assert mc.parse_sweep(["acs.sun_ref=[1,0,0],[0,0,1]", "gyro.layout=tetra_cube"]) == {
        "acs.sun_ref": [[1, 0, 0], [0, 0, 1]], "gyro.layout": ["tetra_cube"]}
    scn = load_scenario(str(short_scenario))
    # the same quantity in another unit replaces the file's key instead of giving it twice
    assert mc.scenario_with(scn, {"gyro.noise_rad_s": 0.01}).gyro.noise == 0.01
    with pytest.raises(ScenarioError, match="unknown key"):
        mc.scenario_with(scn, {"gyro.nosie_dps": 1})
    out = tmp_path / "grid"
    rc = main(["montecarlo", str(short_scenario), "--runs", "8", "--sweep-file", str(f), "--no-plots", "--quiet",
               "--out", str(out)])
    sweep = json.loads((out / "sweep.json").read_text())
    assert rc in (0, 1) and len(sweep["points"]) == 4 and not (out / "sweep.png").exists()
    assert json.loads((out / "points" / "3" / "summary.json").read_text())["params"]["acs_rate_hz"] == 2.0
    capsys.readouterr()
    for bad in (["--sweep", "gyro.nosie_dps=1,2"], ["--sweep", "monitor.threshold=1"], ["--sweep", "gyro.noise_dps"],
                ["--sweep-file", str(tmp_path / "missing.toml")]):
        rc = main(["montecarlo", str(short_scenario), "--runs", "2", *bad, "--out", str(tmp_path / "bad")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith("gse montecarlo: error:"), (bad, err)
    assert not (tmp_path / "bad").exists()  # refused before anything ran or was written
