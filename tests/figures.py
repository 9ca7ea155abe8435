"""Figures the reliability tests measure on their way (packet counts, capacities, recovery lags), kept for
``bench/reliability_figures.py``, which runs those tests and prints what they measured (docs/reliability.md
quotes it). A test asserts its property itself; ``record`` only writes the figure down, one JSON line appended
to the file ``GSE_FIGURES`` names, and does nothing when it is not set (a normal test run)."""

from __future__ import annotations

import json
import os


def record(group: str, name: str, value) -> None:
    """Write down figure ``name`` of ``group`` (``security``, ``recovery``, ``load``); a name recorded several
    times in a run (one per parametrised case) keeps every value."""
    path = os.environ.get("GSE_FIGURES")
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps({"group": group, "name": name, "value": value}, sort_keys=True) + "\n")
