"""Shared test settings: how the suite is spread over pytest-xdist workers, the ``slow`` marker, and the ``serial``
tests that run alone (docs/testing.md, "The project's own suite").

Spreading. The suite runs on pytest-xdist workers (``-n``, ``--dist loadgroup``, pyproject.toml). A work unit is
an ``xdist_group``: by default a test file (its module fixtures are built once, on one worker); a file may split
itself into several groups (tests/test_replay_scenarios.py). The long units are handed out first (``LONG`` below,
measured; ``--no-loadscope-reorder``): a long test that starts last would leave the other workers idle
while it runs alone (xdist's own order, by number of tests, starts the two longest, of one test each, last).

``slow``. Every test of a unit in ``LONG`` or ``LAST``, every ``serial`` test and every test marked ``slow`` in its
file is ``slow``;
``python3 -m pytest -q -m "not slow"`` is the fast subset.

``serial``. A few tests measure the station's capacity and then load it at a fraction of it (tests/test_load.py,
tests/test_udp_drops.py): another worker's test would change what they measure. So every test holds a shared lock
on a file common to the workers, and a ``serial`` test an exclusive one, taken through a turnstile lock so that it
cannot be starved: while it waits and runs, no other test starts. The serial tests are one group handed out first,
and the other tests wait until they are done (so that a serial test never waits behind a long one while every other
worker idles). Without xdist the locks are not taken.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
import time
from pathlib import Path

import pytest

#: the long work units in the order they are handed out, with their seconds on the 2-core machine (the first ones
#: from ``pytest --durations``; the others their CPU seconds, 2026-12-17; those marked 12-18 from the whole suite's
#: ``--durations`` on 2026-12-18, with other work on the machine): all ``slow``. The two longest first (each is one
#: test), then the replays and the tests that wait on real-time runs (test_trust, test_simulate), which partly wait
#: on their links, before the clusters. A unit is a file's name or an ``xdist_group`` a file sets (``file::unit``).
LONG = {
    "test_docs_examples.py": 120,  # 12-18
    "test_first_run.py": 84,  # 12-18: the eight warm runs in one process
    "test_replay_scenarios.py::udp-1": 70,
    "test_replay_scenarios.py::udp-2": 75,
    "test_campaign.py": 120,
    "test_trust.py": 80,  # 12-18
    "test_replay_scenarios.py::serial-1": 50,
    "test_montecarlo_dask.py": 60,
    "test_simulate.py": 40,  # 12-18 (75 with a run that waited 30 s for a killed payload)
    "test_report.py": 25,  # 12-18: the head's tests on a log with nothing to plot
    "test_block_station.py": 37,
    "test_truth_property.py": 40,
    "test_station.py": 26,
    "test_report_pictures.py": 24,
    "test_replay_scenarios.py::can-1": 35,
    "test_block_record.py": 18,
    "test_cli_replay.py": 30,
    "test_montecarlo.py": 15,
    "test_raw_reader.py": 15,
    "test_bulk_mavlink.py": 12,
    "test_foxglove_live.py": 20,
    "test_recovery.py": 15,
    "test_examples.py": 10,
    "test_fuzz.py": 10,
    "test_replay_scenarios.py::nominal-static": 10,  # 12-18: analysed as .tlog (-n 0: 9 s)
    "test_replay_scenarios.py::nominal-spin_40rpm": 10,  # 12-18 (-n 0: 10 s)
    "test_replay_scenarios.py::serial-2": 6,  # 12-25: seed 2 of the link scenarios only (links_of)
    "test_replay_scenarios.py::can-2": 6,
}
#: long units handed out after every other one: they compare the runs of several units above
LAST = {"test_replay_scenarios.py::checks": 30}
#: the group of the ``serial`` tests: first of all
SERIAL_GROUP = "serial"
#: how long a test waits for the serial ones at most (a crashed worker never says they are done)
SERIAL_WAIT_S = 900.0


def _group(item) -> str | None:
    m = item.get_closest_marker("xdist_group")
    if m is None:
        return None
    return str(m.args[0] if m.args else m.kwargs.get("name", "default"))


def pytest_collection_modifyitems(session, config, items):
    first_seen: dict[str, int] = {}
    for k, item in enumerate(items):
        if item.get_closest_marker("serial") is not None:
            item.add_marker(pytest.mark.xdist_group(SERIAL_GROUP))
        elif _group(item) is None:
            item.add_marker(pytest.mark.xdist_group(item.path.name))
        g = _group(item)
        first_seen.setdefault(g, k)
        if g in LONG or g in LAST or g == SERIAL_GROUP:
            item.add_marker(pytest.mark.slow)

    long, last = list(LONG), list(LAST)

    def rank(g: str) -> tuple:
        if g == SERIAL_GROUP:
            return (0, 0)
        if g in LONG:
            return (1, long.index(g))
        return (3, last.index(g)) if g in LAST else (2, first_seen[g])

    # each unit contiguous: the serial tests, the long units, the others in collection order, the last ones
    order = {id(item): k for k, item in enumerate(items)}
    items.sort(key=lambda it: (rank(_group(it)), order[id(it)]))


# ---------------------------------------------------------------------------------------------- serial tests
def _lock_dir() -> Path | None:
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")  # the same for every worker of one run
    return None if run is None else Path(tempfile.gettempdir()) / f"gse-tests-{run}"


def _serial_first(config) -> bool:
    """The serial group is handed out first only with loadgroup scheduling in collection order."""
    # a worker's own ``dist`` is "no"; xdist tells it ``loadgroup`` apart
    loadgroup = getattr(config.option, "loadgroup", False) or config.getoption("dist", None) == "loadgroup"
    return loadgroup and not config.getoption("loadscopereorder", True)


def pytest_collection_finish(session):
    session.config._gse_serial_total = sum(it.get_closest_marker("serial") is not None for it in session.items)


def _serial_done(d: Path) -> int:
    try:
        return (d / "serial-done").stat().st_size
    except FileNotFoundError:
        return 0


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    d = _lock_dir()
    if d is None:
        yield
        return
    d.mkdir(exist_ok=True)
    serial = item.get_closest_marker("serial") is not None
    total = getattr(item.config, "_gse_serial_total", 0)
    if not serial and total and _serial_first(item.config):
        deadline = time.monotonic() + SERIAL_WAIT_S
        while _serial_done(d) < total and time.monotonic() < deadline:
            time.sleep(0.2)
    with open(d / "turnstile", "a") as turn, open(d / "cpu", "a") as cpu:
        fcntl.flock(turn, fcntl.LOCK_EX)
        fcntl.flock(cpu, fcntl.LOCK_EX if serial else fcntl.LOCK_SH)
        if not serial:
            fcntl.flock(turn, fcntl.LOCK_UN)
        try:
            yield  # setup (module fixtures too), call, teardown
        finally:
            fcntl.flock(cpu, fcntl.LOCK_UN)
            if serial:
                fcntl.flock(turn, fcntl.LOCK_UN)
                with open(d / "serial-done", "ab") as f:  # one byte per serial test done
                    f.write(b".")
