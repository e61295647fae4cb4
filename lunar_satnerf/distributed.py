"""Tiles as Dask tasks: an embedded ``LocalCluster`` by default, or a running scheduler.

Dask (``dask.distributed``, the ``dask`` extra) runs one task per tile:

* :func:`open_client` yields a :class:`distributed.Client`: the one given, one connected to
  ``TileOptions.scheduler`` (``tcp://HOST:PORT``, a ``dask scheduler`` with ``dask worker``\\ s
  anywhere that can read the dataset and write ``OUT``), or one of an embedded
  :class:`distributed.LocalCluster` of ``workers`` processes with ``threads_per_worker`` threads
  each, closed afterwards. A scheduler that does not answer within ``connect_timeout_s`` is a
  :class:`~lunar_satnerf.errors.ConfigError` (the CLI's one line and exit 2).
* :func:`run_tasks` submits ``fn(job)`` for every job (``pure=False``: a rerun is a new run; the
  key names the tile), with ``retries``, and collects them with :func:`distributed.as_completed`
  as they finish, logging each and the scheduler's count of tasks still processing. A task that
  raises, or whose worker died more often than the scheduler allows (``KilledWorker``), is
  returned as failed with its error; the other tasks go on.

A worker killed under a task is noticed by the scheduler, which starts the task again on another
worker (or on the restarted one); ``distributed.scheduler.allowed-failures`` is set, for the
embedded cluster, to ``TileOptions.retries``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import uuid

from .errors import ConfigError

__all__ = ["open_client", "run_tasks", "default_workers"]

log = logging.getLogger("lunar_satnerf.distributed")


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ConfigError("tiled builds run on Dask, which is not installed: pip install 'lunar-satnerf[dask]' "
                          "(dask[distributed])") from None
    return distributed


def default_workers(n_tasks: int) -> int:
    """One worker per core, at most one per task (at least 1)."""
    return max(1, min(os.cpu_count() or 1, int(n_tasks)))


@contextlib.contextmanager
def open_client(tiles, n_tasks: int, client=None):
    """A Dask client for ``n_tasks`` tile tasks (module docstring)."""
    if client is not None:
        yield client
        return
    distributed = _distributed()
    if tiles.scheduler is not None:
        try:
            c = distributed.Client(tiles.scheduler, timeout=f"{float(tiles.connect_timeout_s)}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"--scheduler {tiles.scheduler}: no Dask scheduler answered within "
                              f"{tiles.connect_timeout_s:g} s ({type(exc).__name__}); start one with `dask scheduler` "
                              "(and `dask worker ADDRESS`), or leave --scheduler out for local workers") from None
        try:
            yield c
        finally:
            c.close()
        return
    import dask

    logging.getLogger("distributed").setLevel(max(logging.WARNING, logging.getLogger("distributed").level))
    workers = tiles.workers or default_workers(n_tasks)
    with dask.config.set({"distributed.scheduler.allowed-failures": int(tiles.retries)}):
        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=int(tiles.threads_per_worker),
                                           processes=True, dashboard_address=None, silence_logs=logging.ERROR)
    try:
        with distributed.Client(cluster) as c:
            yield c
    finally:
        cluster.close()


def run_tasks(client, fn, jobs, retries: int = 0, **kwargs) -> dict:
    """Run ``fn(job, **kwargs)`` for every job (each with a ``name``); ``{name: ("done", result)}``
    or ``{name: ("failed", "ErrorType: message")}``."""
    distributed = _distributed()
    run = uuid.uuid4().hex[:8]
    futures = {}
    for job in jobs:
        f = client.submit(fn, job, key=f"tile-{job.name}-{run}", pure=False, retries=int(retries), **kwargs)
        futures[f] = job.name
    out = {}
    for f in distributed.as_completed(list(futures)):
        name = futures[f]
        if f.status == "finished":
            out[name] = ("done", f.result())
        else:
            exc = f.exception()
            out[name] = ("failed", f"{type(exc).__name__}: {exc}")
            log.warning("tile %s failed: %s", name, out[name][1])
        busy = sum(len(v) for v in client.processing().values())
        log.info("tile %s %s (%d of %d finished, %d processing on the cluster)", name, out[name][0], len(out),
                 len(futures), busy)
    return out
