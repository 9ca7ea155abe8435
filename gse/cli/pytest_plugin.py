"""gse's pytest plugin: fixtures for integration tests against a live payload or a simulated one (docs/testing.md).

Registered with the ``pytest11`` entry point, so any project whose environment has gse installed gets it
(``-p no:gse`` turns it off). Fixtures:

- ``gse_station``: a started ``gse.cli.procedure.TestStation`` on the link ``--gse-link`` (or ``GSE_LINK``) names,
  default ``udpin:127.0.0.1:0`` (any free port, for the simulated payload), writing under the test's ``tmp_path``
  (``tmp_path / "gse"``: run.mcap, summary.json; report.html with ``--gse-report``); ``--gse-config`` (or
  ``GSE_CONFIG``) its ``--config`` file, ``GSE_SIGNING_KEY`` (hex) its MAVLink 2 key. Stopped at teardown if the
  test has not.
- ``simulated_payload``: ``gse simulate SCENARIO`` started as a child process pointed at ``gse_station`` (a
  ``gse.cli.procedure.PayloadProcess``), stopped at teardown. The scenario and its options come from the test's
  ``@pytest.mark.gse_simulate(scenario, speed=1.0, seed=None, duration_s=None)`` (default: ``--gse-scenario``,
  itself ``static``). When ``--gse-link``/``GSE_LINK`` names a link, the payload on it is the real one and
  nothing is started (the fixture's value is None): the same test file runs against the hardware.
- ``gse_link``: the link the station opens.

Nothing of gse is imported until a fixture is used.
"""

from __future__ import annotations

import os

import pytest

DEFAULT_LINK = "udpin:127.0.0.1:0"


def pytest_addoption(parser) -> None:
    group = parser.getgroup("gse", "gse ground station (docs/testing.md)")
    group.addoption("--gse-link", default=None, metavar="LINK",
                    help="the link gse_station opens, in gse live's forms (default: $GSE_LINK, else "
                    f"{DEFAULT_LINK} for a simulated payload); naming one means the real payload is on it, so "
                    "simulated_payload starts nothing")
    group.addoption("--gse-config", default=None, metavar="FILE",
                    help="the station configuration (gse live --config) of gse_station (default: $GSE_CONFIG)")
    group.addoption("--gse-report", action="store_true", default=False,
                    help="gse_station also writes report.html at the end of each test (a few seconds each)")
    group.addoption("--gse-scenario", default=None, metavar="SCENARIO",
                    help="the scenario simulated_payload runs when the test has no gse_simulate mark "
                    "(default: static)")


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", "gse_simulate(scenario='static', speed=1.0, seed=None, duration_s=None): the scenario and "
        "options of the simulated_payload fixture (gse simulate)")


def _given_link(config) -> str | None:
    return config.getoption("--gse-link") or os.environ.get("GSE_LINK") or None


@pytest.fixture
def gse_link(request) -> str:
    """The link gse_station opens: ``--gse-link``, ``GSE_LINK``, or ``udpin:127.0.0.1:0``."""
    return _given_link(request.config) or DEFAULT_LINK


@pytest.fixture
def gse_station(request, tmp_path, gse_link):
    """A started ``gse.cli.procedure.TestStation`` on ``gse_link``, writing into ``tmp_path / "gse"``."""
    from gse.cli.procedure import TestStation

    config = request.config.getoption("--gse-config") or os.environ.get("GSE_CONFIG") or None
    key = os.environ.get("GSE_SIGNING_KEY") or None
    station = TestStation(gse_link, tmp_path / "gse", config=config, signing_key=key,
                          write_report=request.config.getoption("--gse-report"))
    station.start()
    try:
        yield station
    finally:
        if station.running:
            station.stop()
        print(f"gse_station: {gse_link}, outputs in {station.out_dir}")  # shown with a failing test's output


@pytest.fixture
def simulated_payload(request, gse_station):
    """``gse simulate`` pointed at ``gse_station`` (a ``gse.cli.procedure.PayloadProcess``), or None when a real
    payload is on ``--gse-link``/``GSE_LINK``."""
    if _given_link(request.config):
        yield None
        return
    from gse.cli.procedure import simulate_for

    mark = request.node.get_closest_marker("gse_simulate")
    args = dict(mark.kwargs) if mark is not None else {}
    scenario = (mark.args[0] if mark is not None and mark.args else
                args.pop("scenario", None) or request.config.getoption("--gse-scenario") or "static")
    args.pop("scenario", None)
    payload = simulate_for(gse_station, scenario, **args)
    try:
        yield payload
    finally:
        payload.stop()
        print(f"simulated_payload: {payload.line}")
