"""Real Dask clusters for the tests, on 127.0.0.1 only.

``external_cluster`` starts a cluster the way a real one is joined: a ``dask scheduler`` process and ``dask worker``
processes (the ``dask`` command line that ``distributed`` installs), connected through a scheduler file; it yields
the scheduler's ``tcp://127.0.0.1:port`` address and the worker processes (a test may kill one). Everything is
stopped at the end.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path


def _dask_command() -> list[str]:
    exe = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    return [exe] if exe else [sys.executable, "-m", "distributed.cli.dask_scheduler"]


@contextlib.contextmanager
def external_cluster(tmp_path: Path, workers: int = 2, timeout_s: float = 60.0):
    """A ``dask scheduler`` and ``workers`` single-threaded ``dask worker`` processes on 127.0.0.1; yields
    ``(address, worker_processes)``."""
    from distributed import Client

    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    dask = _dask_command()
    logs = []
    procs: list[subprocess.Popen] = []

    def spawn(args, name):
        log = open(tmp_path / f"{name}.log", "wb")
        logs.append(log)
        p = subprocess.Popen(dask + args, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        procs.append(p)
        return p

    try:
        spawn(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file",
               str(sched_file)], "scheduler")
        deadline = time.monotonic() + timeout_s
        while not sched_file.exists() or not sched_file.read_text().strip():
            if time.monotonic() > deadline or procs[0].poll() is not None:
                raise RuntimeError("dask scheduler did not start: " + (tmp_path / "scheduler.log").read_text())
            time.sleep(0.1)
        time.sleep(0.2)  # the file is written in one go, but let the writer close it
        address = json.loads(sched_file.read_text())["address"]
        wprocs = [spawn(["worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard", "--host",
                         "127.0.0.1", "--name", f"w{i}"], f"worker{i}") for i in range(workers)]
        with Client(address, timeout=timeout_s) as c:
            c.wait_for_workers(workers, timeout=timeout_s)
        yield address, wprocs
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in reversed(procs):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
