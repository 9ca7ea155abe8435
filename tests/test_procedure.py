"""The test-procedure API (``gse.cli.procedure``) and its pytest plugin (``gse.cli.pytest_plugin``), on real links.

The worked example of docs/testing.md is ``tests/test_procedure_example.py`` (run as it is, and checked here to be
the docs' text). These tests cover the rest: failed waits and what they say, the uplink's round trip (a filter
reset the payload counts), a flag awaited and asserted absent, a payload that cannot start, the plugin's
registration, and that the samples the API hands out are the station's own (``block_samples``), path for path.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata as md
import re
import time
from pathlib import Path

import pytest

from decoders.bulk_sources import BulkTlogSource
from decoders.mavlink_sources import TlogSource
from decoders.samples import RESET_ALL
from gse.station.block_station import block_samples
from gse.station.config import StationConfig
from gse.cli.procedure import PayloadProcess, TestStation
from gse.cli.run import run_station

ROOT = Path(__file__).resolve().parents[1]


def test_the_entry_point_gives_pytest_the_fixtures(request):
    eps = [e for e in md.entry_points(group="pytest11") if e.name == "gse"]
    assert [e.value for e in eps] == ["gse.cli.pytest_plugin"]
    import gse.cli.pytest_plugin

    assert request.config.pluginmanager.get_plugin("gse") is gse.cli.pytest_plugin  # loaded through it in this run
    assert request.config.getoption("--gse-link") is None


def test_docs_example_is_the_example_test():
    text = (ROOT / "docs" / "testing.md").read_text()
    m = re.search(r"<!-- tests/test_procedure_example\.py -->\n```python\n(.*?)```\n", text, re.S)
    assert m, "docs/testing.md has no python block marked <!-- tests/test_procedure_example.py -->"
    assert m.group(1) == (ROOT / "tests" / "test_procedure_example.py").read_text()
    for doc in ("README.md", "docs/user-guide.md"):
        assert "testing.md" in (ROOT / doc).read_text(), f"{doc} does not link docs/testing.md"


def test_failed_waits_say_what_was_seen_on_a_silent_link(tmp_path):
    with TestStation("udpin:127.0.0.1:0", tmp_path / "out", write_report=False) as st:
        assert st.running and st.address[0] == "127.0.0.1" and st.address[1] > 0
        t0 = time.monotonic()
        with pytest.raises(AssertionError) as e:
            st.await_samples("gyro", 5, timeout_s=0.5)
        assert 0.5 <= time.monotonic() - t0 < 3
        msg = str(e.value)
        assert "waited 0.5 s for 5 gyro samples (from #0), got 0" in msg
        assert "'gyro': 0" in msg and "nothing received" in msg and "flags raised: none" in msg
        with pytest.raises(AssertionError, match=r"waited 0.3 s for GYRO_FAULT to be raised; it was not"):
            st.await_flag("GYRO_FAULT", timeout_s=0.3)
        with pytest.raises(AssertionError, match=r"cannot send AcsStimulus on udpin:127.0.0.1:0: no payload heard"):
            st.send_stimulus((0, 0, 0, 1), (4e-4, 0, 0, 4e-4, 0, 4e-4), 1_000_000, peer_timeout_s=0.2)
        with pytest.raises(ValueError, match="unknown flag 'ATTITUDE_DIVERGENT'"):
            st.assert_no_flag("ATTITUDE_DIVERGENT")  # a typo must not pass as "never raised"
        with pytest.raises(ValueError, match="unknown sample kind 'gyros'"):
            st.await_samples("gyros", 1, timeout_s=0.1)
        st.assert_no_flag("ATTITUDE_DIVERGENCE")
        res = st.stop()
    assert st.stop() is res and not st.running
    assert res.summary["verdict"] == "inconclusive" and res.exit_code == 3
    assert [r["reason"] for r in res.summary["verdict_reasons"]] == ["no_telemetry"]
    assert st.summary() is res.summary and st.mcap_path.stat().st_size > 0
    assert not (tmp_path / "out" / "report.html").exists()


def test_a_payload_that_cannot_start_says_why():
    p = PayloadProcess("no_such_scenario", "udpout:127.0.0.1:9")
    with pytest.raises(AssertionError, match=r"gse simulate no_such_scenario on udpout:127.0.0.1:9 exited 2 before "
                                             r"it sent anything: gse simulate: error: .*no_such_scenario"):
        p.start()
    assert p.returncode == 2 and not p.running


@pytest.mark.gse_simulate("static", speed=2)
def test_reset_round_trip_failed_waits_and_a_raised_flag(gse_station, simulated_payload):
    st = gse_station
    assert simulated_payload.running and simulated_payload.link == "udpout:%s:%d" % st.address
    st.await_samples("gyro", 5, timeout_s=10)
    # a wait that fails on a live link reports what did arrive
    with pytest.raises(AssertionError) as e:
        st.await_samples("estimate", 1, timeout_s=0.5)  # nobody plays the ACS: the payload's filter never starts
    msg = str(e.value)
    assert "waited 0.5 s for 1 estimate samples (from #0), got 0" in msg
    assert re.search(r"'gyro': [1-9]\d*", msg) and "'estimate': 0" in msg and "bytes_in" in msg
    with pytest.raises(AssertionError, match=r"for 1 status samples matching the condition \(from #0\), got 0"):
        st.await_samples("status", 1, timeout_s=0.3, where=lambda s: s.resets > 0)
    # the uplink: a filter reset, sent over the station's link, counted by the payload in its status
    assert st.send_reset().what == RESET_ALL
    status = st.await_samples("status", 1, timeout_s=5, where=lambda s: s.resets > 0)
    assert status[0].resets == 1
    # a flag raised for real: the payload goes away, LINK_SILENT after 3 s of silence on the ground clock
    assert simulated_payload.stop() == 0 and "stopped by user" in simulated_payload.line
    assert "1 filter resets" in simulated_payload.line
    ev = st.await_flag("LINK_SILENT", timeout_s=8)
    assert ev["kind"] == "raise" and ev["evidence"]["threshold_s"] == 3.0
    with pytest.raises(AssertionError, match=r"LINK_SILENT was raised 1 time\(s\), first at .* nothing received"):
        st.assert_no_flag("LINK_SILENT")
    summary = st.stop().summary
    names = [f["name"] for f in summary["flags"]]
    assert "LINK_SILENT" in names and not set(names) & set(summary["fail_on"])  # and STALE_DATA: no ACS played
    assert summary["counts"]["gyro"] == len(st.samples("gyro"))
    assert summary["counts"]["status"] == len(st.samples("status"))


def test_block_samples_are_the_items_samples(tmp_path):
    """What the API hands out from the block path is what the per-item station takes, item for item: a log with
    rejected values (NaN estimates: items the kernel takes without a sample) after a start-up that goes through
    ``Station.process``."""
    from replay.payload import simulate
    from replay.recordings import write_tlog
    from replay.scenario import load_scenario

    scn = dataclasses.replace(load_scenario("onboard_state_nan"), duration_s=60.0)
    path = tmp_path / "nan.tlog"
    write_tlog(path, simulate(scn, seed=3))
    got = []
    res = run_station(BulkTlogSource(path, block_size=20000), tmp_path / "out", StationConfig(),
                      write_report=False, on_item=lambda station, blk: got.extend(block_samples(blk)) if blk else None)
    info = res.summary["block_path"]
    assert info["kernel_items"] > 0 and info["python_items"] > 0 and res.summary["link"]["rejected"]["non_finite"]
    src = TlogSource(path)
    want = []
    while (item := src.read()) is not None:
        want += item.samples
    assert len(got) == len(want) == sum(res.summary["counts"].values())
    assert got == want
