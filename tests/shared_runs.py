"""Runs shared by every test of one pytest run, whichever xdist worker needs them first (tests/conftest.py).

``shared(tmp_path_factory, key, make)`` returns ``make(out_dir)``, computed once per pytest run: under xdist the
result is pickled into a directory common to the workers (the parent of the workers' base temporary directories),
under a lock per key, so a second worker that needs the same run waits for it or reads it instead of running it
again; without xdist it is kept in memory. ``make`` writes its files under ``out_dir``, which the result may point
to. A ``make`` that raises is not kept: the next caller tries again (and fails the same way).
"""

from __future__ import annotations

import fcntl
import os
import pickle
import re
from pathlib import Path

_MEMORY: dict = {}


def _root(tmp_path_factory) -> Path:
    base = tmp_path_factory.getbasetemp()
    # under xdist each worker's base is <run's base>/popen-gwN: the run's base is common to the workers
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "shared-runs"
    root.mkdir(exist_ok=True)
    return root


def shared(tmp_path_factory, key: str, make):
    if key in _MEMORY:
        return _MEMORY[key]
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", key)
    root = _root(tmp_path_factory)
    done = root / f"{name}.pickle"
    with open(root / f"{name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if done.exists():
                result = pickle.loads(done.read_bytes())
            else:
                result = make(root / name)
                tmp = root / f"{name}.pickle.tmp"
                tmp.write_bytes(pickle.dumps(result))
                os.replace(tmp, done)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    _MEMORY[key] = result
    return result
