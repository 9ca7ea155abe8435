"""``gse montecarlo --workers N | --scheduler ADDRESS``: the chunks of a study (or of every point of a sweep) as
Dask tasks.

Every chunk of every study (``replay.montecarlo.plan_study``) is one task, all submitted at once; each returns
its :class:`~replay.montecarlo.ChunkStats`, and the client adds them up per study in chunk order
(:class:`~replay.montecarlo.StudyTotals`), holding back a chunk that finishes before its predecessors. The
chunks, their seeds and the order of the additions are the in-process study's, so the result is the same bit
for bit on any number of workers. A worker loads the compiled kernels before its first chunk (:class:`WarmUp`, a
worker plugin: also on a worker that joins later).

``--workers N`` starts a ``distributed.LocalCluster`` of N single-threaded worker processes on this machine;
``--scheduler tcp://HOST:PORT`` joins a running cluster (``dask scheduler`` and ``dask worker`` processes with this
package installed).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import urllib.request
from typing import Iterator

from distributed.diagnostics.plugin import WorkerPlugin

from . import montecarlo
from .montecarlo import ChunkStats, ChunkTask, StudyPlan, StudyResult
from .scenario import Scenario


class ClusterError(RuntimeError):
    """The cluster could not be started or reached (the message says which and why)."""


def montecarlo_chunk(scn: Scenario, task: ChunkTask) -> ChunkStats:
    """One chunk on a worker (the task's name in Dask's progress bar and dashboard)."""
    montecarlo.warm_up()  # done by the plugin already; a no-op then
    return montecarlo.run_chunk(scn, task)


def noop(x=None):
    """A task that does nothing (the bench's scheduler overhead)."""
    return x


class WarmUp(WorkerPlugin):
    """Compile (or load from numba's cache) the study's kernels when a worker starts or joins."""

    name = "gse-montecarlo-warm-up"

    def setup(self, worker) -> None:
        montecarlo.warm_up()


@contextlib.contextmanager
def connect(workers: int | None = None, scheduler: str | None = None, timeout_s: float | None = None) -> Iterator:
    """A ``distributed.Client``: of a new ``LocalCluster`` of ``workers`` single-threaded processes, or of the
    running cluster at ``scheduler`` (waiting ``timeout_s`` for it; default Dask's
    ``distributed.comm.timeouts.connect``, 30 s unless configured). Every worker is warmed up before this yields;
    everything this started is closed at the end. Raises :class:`ClusterError`."""
    import dask
    from distributed import Client, LocalCluster

    if timeout_s is None:
        timeout_s = dask.utils.parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), default="s")
    cluster = client = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout=timeout_s)
            except (OSError, TimeoutError, ValueError) as e:
                raise ClusterError(f"cannot connect to the Dask scheduler at {scheduler}: {e}") from None
            try:
                client.wait_for_workers(1, timeout=timeout_s)
            except TimeoutError:
                raise ClusterError(f"the Dask scheduler at {scheduler} has no worker (waited {timeout_s:g} s)") from None
        else:
            montecarlo.warm_up()  # compile here once, so that the workers load the cache instead of all compiling
            try:
                # the scheduler's HTTP server (the dashboard with bokeh, a page saying it is missing without) on
                # any free port: Dask's default 8787 may be another cluster's
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                       dashboard_address=":0", silence_logs=logging.ERROR)
            except (OSError, TimeoutError, RuntimeError) as e:
                raise ClusterError(f"cannot start a LocalCluster of {workers} workers: {e}") from None
            client = Client(cluster)
        client.register_plugin(WarmUp())
        yield client
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


def dashboard(client) -> str | None:
    """The dashboard's address when the scheduler runs one, else None (no HTTP server, or one that only says
    that bokeh is missing)."""
    try:
        link = client.dashboard_link
    except (KeyError, AttributeError):
        return None
    if not link:
        return None
    try:
        with urllib.request.urlopen(link, timeout=3) as r:
            page = r.read(4096).decode("utf-8", "replace")
    except (OSError, ValueError):
        return None
    return None if "for the dashboard" in page and "needs" in page else link


def describe(client) -> str:
    """``2 workers at tcp://127.0.0.1:PORT`` and the dashboard or its absence, for one line on stderr."""
    info = client.scheduler_info()
    n = len(info.get("workers", {}))
    link = dashboard(client)
    board = f"dashboard {link}" if link else "no dashboard (the scheduler runs none: it needs bokeh)"
    return f"{n} Dask worker{'s' if n != 1 else ''} at {client.scheduler.address}; {board}"


def run_plans(client, plans: list[StudyPlan], progress_bar: bool = False) -> list[StudyResult]:
    """Every chunk of ``plans`` on the cluster, submitted at once; one result per plan, the in-process
    ``montecarlo.run_plans``'s bit for bit. ``progress_bar``: ``distributed.progress`` on stdout (a terminal)."""
    from distributed import as_completed, progress

    futures, where = [], {}
    for pi, plan in enumerate(plans):
        for task in plan.tasks:
            f = client.submit(montecarlo_chunk, plan.scn, task, pure=False)
            where[f.key] = (pi, task.index)
            futures.append(f)
    totals = [plan.totals() for plan in plans]
    bar = None
    if progress_bar:
        # the bar waits until every key it tracks is known to the scheduler: folded futures are released only
        # after it has finished (their results, 14 floats per gyro step each, stay on the workers until then)
        bar = threading.Thread(target=progress, args=(futures,), kwargs={"multi": False}, daemon=True)
        bar.start()
    held: dict[tuple[int, int], ChunkStats] = {}
    try:
        for f in as_completed(futures):
            pi, ci = where[f.key]
            held[(pi, ci)] = f.result()  # a chunk that raised raises here
            if bar is None:
                f.release()
            acc = totals[pi]
            while (pi, acc.next) in held:  # in chunk order; a chunk that came early waits for its turn
                acc.add(held.pop((pi, acc.next)))
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        if bar is not None:
            bar.join(timeout=5)
    return [acc.result() for acc in totals]
