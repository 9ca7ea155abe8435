"""``gse example``: the example recordings are what the README says, deterministic for a seed, small, and the
station finds in them what they were made to hold (run through the real station, not inspected)."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader

from decoders.links import open_source
from gse.cli.commands import main, open_input
from gse.station.config import load_config
from gse.recording.recover import recover
from gse.cli.run import run_station
from replay.examples import BENCH_EPOCH_US, PASS_EPOCH_US, write_examples

NAMES = {"pass.toml", "bench.toml", "station.toml", "pass.tlog", "bench.log", "bench.asc", "bench.blf",
         "bench.mcap", "broken.mcap", "README.txt"}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The same seed written twice (from two working directories, the same relative --out) and another seed."""
    import os

    root = tmp_path_factory.mktemp("examples")
    out = {}
    cwd = os.getcwd()
    try:
        for key, seed in (("a", 1), ("b", 1), ("c", 2)):
            (root / key).mkdir()
            os.chdir(root / key)
            out[key] = write_examples("examples", seed)
    finally:
        os.chdir(cwd)
    return root, out


def _mcap(path: Path):
    with open(path, "rb") as f:
        r = make_reader(f)
        meta = [(m.name, {k: v for k, v in m.metadata.items() if not (m.name == "gse.recorder"
                                                                      and k == "start_time_ns")})
                for m in r.iter_metadata()]
        msgs = [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in r.iter_messages()]
    return meta, msgs


def _analyse(path: Path, out: Path):
    config = load_config(None)
    return run_station(open_input(str(path), config), out, config, source_desc=str(path),
                       write_report=False).summary


def test_the_set_is_complete_small_and_deterministic_for_a_seed(made):
    root, res = made
    a, b, c = (root / k / "examples" for k in "abc")
    assert {p.name for p in a.iterdir()} == NAMES == set(res["a"].files)
    assert sum(p.stat().st_size for p in a.iterdir()) < 5_000_000
    for name in sorted(NAMES - {"bench.mcap", "broken.mcap"}):
        assert (a / name).read_bytes() == (b / name).read_bytes(), f"{name} differs for the same seed"
    # the MCAPs: the same records; only the wall clock of the station run that wrote them differs
    assert _mcap(a / "bench.mcap") == _mcap(b / "bench.mcap")
    assert (a / "broken.mcap").stat().st_size == (b / "broken.mcap").stat().st_size
    # another seed is other data
    for name in ("pass.tlog", "bench.log", "bench.blf"):
        assert (a / name).read_bytes() != (c / name).read_bytes(), f"{name} does not depend on the seed"
    assert "seed = 2" in (c / "pass.toml").read_text() and "seed = 1" in (a / "pass.toml").read_text()


def test_the_tlog_pass_has_line_noise_and_a_gyro_fault(made, tmp_path):
    root, res = made
    ex = root / "a" / "examples"
    data = (ex / "pass.tlog").read_bytes()
    assert struct.unpack(">Q", data[:8])[0] == PASS_EPOCH_US  # receive time of payload time 0
    link = res["a"].link
    assert link["corrupted"] > 0 and link["garbage_bytes"] > 0 and res["a"].garbage_runs > 0
    s = _analyse(ex / "pass.tlog", tmp_path / "pass")
    assert s["verdict"] == "fail"
    faults = [f for f in s["flags"] if f["name"] == "GYRO_FAULT"]
    assert faults and 120.0 < faults[0]["raised_s"] < 122.0  # the bias step is at 120 s
    assert s["link"]["crc_failures"] > 0  # the flipped bits
    assert s["link"]["bytes_skipped"] > 0  # the random bytes
    assert s["counts"]["gyro"] > 0.99 * 1801 - link["corrupted"] - 5
    assert not s["verdict_reasons"]


def test_the_three_can_files_hold_the_same_healthy_bench(made, tmp_path):
    root, res = made
    ex = root / "a" / "examples"
    summaries = {sfx: _analyse(ex / f"bench{sfx}", tmp_path / sfx[1:]) for sfx in (".log", ".asc", ".blf")}
    for sfx, s in summaries.items():
        assert s["verdict"] == "pass" and s["flags"] == [], sfx
        assert s["link"]["crc_failures"] == res["a"].bench_error_frames == 2, sfx  # the two bus error frames
        assert s["link"]["frames_in"] + 2 == res["a"].bench_frames, sfx  # error frames are no data frames
    counts = {sfx: s["counts"] for sfx, s in summaries.items()}
    assert counts[".log"] == counts[".asc"] == counts[".blf"] and counts[".log"]["gyro"] == 601
    metrics = {sfx: s["metrics"] for sfx, s in summaries.items()}
    assert metrics[".log"] == metrics[".blf"]
    with open_source(str(ex / "bench.blf")) as src:
        first = next(iter(src))
    assert first.rx_time_ns == BENCH_EPOCH_US * 1000


def test_the_mcaps_are_a_station_run_and_a_cut_copy(made, tmp_path):
    root, res = made
    ex = root / "a" / "examples"
    whole, broken = (ex / "bench.mcap").read_bytes(), (ex / "broken.mcap").read_bytes()
    assert whole.startswith(broken) and len(broken) < len(whole)
    meta, msgs = _mcap(ex / "bench.mcap")
    names = [n for n, _ in meta]
    assert "gse.result" in names and "gse.config" in names
    r = recover(ex / "broken.mcap", tmp_path / "fixed.mcap")
    assert r.truncated and 0 < r.messages < len(msgs)
    s = _analyse(tmp_path / "fixed.mcap", tmp_path / "fixed")
    assert s["verdict"] == "pass" and s["counts"]["gyro"] > 300


def test_the_command_refuses_a_non_empty_directory_unless_forced(tmp_path, capsys):
    out = tmp_path / "ex"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    assert main(["example", "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert not (out / "pass.tlog").exists()
    assert main(["example", "--out", str(out), "--quiet", "--force", "--seed", "3"]) == 0
    assert (out / "mine.txt").read_text() == "keep" and (out / "pass.tlog").is_file()
    assert "seed = 3" in (out / "bench.toml").read_text()
