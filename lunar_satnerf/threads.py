"""How many threads a build gives torch and the BLAS under numpy: the cores it may use, shared.

**The cores a process may use** (:func:`usable_cores`): its CPU affinity
(:func:`os.sched_getaffinity`: what ``taskset``, cpusets, Slurm and Kubernetes pinning set),
capped by the CPU quota of its control group (``docker --cpus``, Kubernetes limits: cgroup v2
``cpu.max``, or v1 ``cpu.cfs_quota_us / cpu.cfs_period_us``), rounded up, at least 1. Torch sizes
its pool by the affinity alone and ignores quotas.

**Shared with the other builds on those cores** (:class:`ThreadShare`). On a shared machine
two builds that each take every core oversubscribe it: OpenMP threads spin at barriers while a
sibling is descheduled (here a 2-thread build took 30 times longer than usual while the machine
was busy; two standard builds side by side took 13-14 min against 6 min with one thread each).
So while a build trains it holds a claim, a small JSON file ``<host>-<pid>.json`` (its CPU set)
in :func:`claims_dir`, and takes ``max(1, cores // builds)`` threads, ``builds`` counting the
live claims (a process of this host still running) whose CPU sets overlap its own. It checks
again at every training record (:meth:`ThreadShare.__call__`), so a build started alone uses
every core, gives half back when a second starts beside it, and takes them again when that one
ends. Work other than builds counts too: the machine's 1-minute load average less this build's
own threads is the cores' worth already busy, and the share is capped by the cores left
(:func:`_free_cores`, at least 1): on this 2-core machine, crowded by other work (load ~25), a
build alone with 2 threads took 1.34 s per step where two builds of 1 thread took 0.31 s
(docs/benchmarks/threads.md). A claim is removed when the build ends; one left by a killed process is ignored (and
removed) once its process is gone.

**Who decides**, in order: an explicit count (``lunar-dem build --threads``, or the
``LUNAR_DEM_THREADS`` environment variable); ``OMP_NUM_THREADS`` where the user set it (torch and
OpenBLAS already follow it; nothing is shared); else the share above, capped by a Dask worker's
thread count where the build runs as a Dask task (:func:`dask_worker_threads`; the tasks of one
worker share its threads). Torch's intra-op pool is set with :func:`torch.set_num_threads`, the
BLAS and OpenMP pools of the process (numpy's OpenBLAS) with ``threadpoolctl``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import tempfile
from pathlib import Path

from .errors import ConfigError

__all__ = ["usable_cores", "cgroup_cpu_quota", "dask_worker_threads", "claims_dir", "ThreadShare",
           "THREADS_ENV", "CLAIMS_ENV"]

log = logging.getLogger("lunar_satnerf.threads")

#: environment variable with an explicit thread count for builds
THREADS_ENV = "LUNAR_DEM_THREADS"
#: environment variable naming the folder of the running builds' claims
CLAIMS_ENV = "LUNAR_DEM_THREAD_CLAIMS"
#: cgroup files read for the CPU quota (v2, then v1)
_CGROUP_V2 = Path("/sys/fs/cgroup/cpu.max")
_CGROUP_V1 = (Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us"), Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us"))


def _affinity() -> set[int]:
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return set(range(os.cpu_count() or 1))


def cgroup_cpu_quota(v2: Path = _CGROUP_V2, v1=_CGROUP_V1) -> float | None:
    """CPUs' worth of time the control group may use (``quota / period``), or ``None`` (no
    quota, or no cgroup file readable).

    >>> import pathlib, tempfile
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "cpu.max"
    >>> _ = f.write_text("150000 100000\\n")
    >>> cgroup_cpu_quota(f, ())
    1.5
    >>> _ = f.write_text("max 100000\\n")
    >>> cgroup_cpu_quota(f, ()) is None
    True
    """
    try:
        quota, period = v2.read_text().split()[:2]
        return None if quota == "max" else float(quota) / float(period)
    except (OSError, ValueError):
        pass
    try:
        quota, period = (float(p.read_text().strip()) for p in v1)
        return None if quota <= 0 or period <= 0 else quota / period
    except (OSError, ValueError, TypeError):
        return None


def usable_cores() -> int:
    """The cores this process may use: its affinity, capped by its cgroup quota (rounded up)."""
    n = len(_affinity())
    quota = cgroup_cpu_quota()
    if quota is not None:
        n = min(n, max(1, math.ceil(quota - 1e-9)))
    return max(1, n)


def dask_worker_threads() -> int | None:
    """The thread count of the Dask worker running this code, or ``None`` outside a worker (or
    without ``distributed``)."""
    try:
        from distributed import get_worker
    except ImportError:
        return None
    try:
        worker = get_worker()
    except ValueError:
        return None
    n = getattr(getattr(worker, "state", None), "nthreads", None) or getattr(worker, "nthreads", None)
    return int(n) if n else None


def claims_dir() -> Path:
    """The folder of the running builds' claims (``LUNAR_DEM_THREAD_CLAIMS``, else the temporary
    folder's ``lunar-dem-threads``)."""
    return Path(os.environ.get(CLAIMS_ENV) or Path(tempfile.gettempdir()) / "lunar-dem-threads")


def _load_average() -> float | None:
    """The machine's 1-minute load average, or ``None`` where the platform has none."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def _free_cores(cores: int, load: float | None, own_threads: int) -> int:
    """Of ``cores``, those not busy with other work: ``cores - (load - own_threads)``, rounded,
    between 1 and ``cores`` (``cores`` without a load average).

    >>> _free_cores(2, 2.1, 2), _free_cores(2, 25.0, 2), _free_cores(4, 2.2, 1), _free_cores(4, None, 0)
    (2, 1, 3, 4)
    """
    if load is None:
        return cores
    other = max(0.0, load - own_threads)
    return int(min(cores, max(1, round(cores - other))))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _count(value, source: str) -> int:
    """A positive thread count, or :class:`ConfigError` naming where it came from."""
    text = str(value).strip()
    if isinstance(value, bool) or not text.isdigit() or int(text) < 1:
        raise ConfigError(f"{source} must be a positive number of threads, got {value!r}")
    return int(text)


def _decided(threads) -> tuple[int | None, str]:
    """An explicit count and its source: ``threads``, else ``LUNAR_DEM_THREADS``, else a valid
    ``OMP_NUM_THREADS`` (its first level); ``(None, "")`` where none is set."""
    if threads is not None:
        return _count(threads, "--threads"), "--threads"
    if os.environ.get(THREADS_ENV):
        return _count(os.environ[THREADS_ENV], THREADS_ENV), THREADS_ENV
    omp = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if omp.isdigit() and int(omp) >= 1:
        return int(omp), "OMP_NUM_THREADS"
    return None, ""


class ThreadShare:
    """The thread count of one build (see the module docstring); a context manager that holds
    the claim while the build trains, and a training callback that re-balances.

    Parameters
    ----------
    threads:
        An explicit count (``None``: ``LUNAR_DEM_THREADS``, ``OMP_NUM_THREADS``, or the share).
    worker_threads:
        A cap (a Dask worker's threads); default :func:`dask_worker_threads`.
    folder:
        The claims folder (default :func:`claims_dir`).
    """

    def __init__(self, threads=None, *, worker_threads=None, folder=None):
        self.fixed, self.source = _decided(threads)
        self.cpus = _affinity()
        self.cores = usable_cores()
        self.worker_threads = worker_threads if worker_threads is not None else dask_worker_threads()
        self.folder = Path(folder) if folder is not None else claims_dir()
        self.claim = self.folder / f"{socket.gethostname()}-{os.getpid()}.json"
        self.threads = None
        self.builds = 1
        self.load = None
        self.changes = 0

    # ---- the share ----------------------------------------------------------------------
    def sharing(self) -> int:
        """Running builds (this one included) whose CPU sets overlap this one's."""
        host = socket.gethostname()
        n = 1
        try:
            entries = list(self.folder.glob("*.json"))
        except OSError:
            return n
        for p in entries:
            if p == self.claim:
                continue
            try:
                d = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
            if d.get("host") == host and not _alive(int(d.get("pid", -1))):
                p.unlink(missing_ok=True)
                continue
            if set(d.get("cpus") or ()) & self.cpus:
                n += 1
        return n

    def wanted(self) -> int:
        """The thread count now."""
        if self.fixed is not None:
            return self.fixed
        self.builds = self.sharing()
        self.load = _load_average()
        n = max(1, min(self.cores // self.builds, _free_cores(self.cores, self.load, self.threads or 0)))
        if self.worker_threads:
            n = min(n, int(self.worker_threads))
        return n

    def apply(self) -> int:
        """Set torch's and the BLAS pools' thread count to :meth:`wanted`; returns it."""
        import torch

        n = self.wanted()
        if n != self.threads:
            torch.set_num_threads(n)
            _limit_blas(n)
            if self.threads is not None:
                self.changes += 1
                log.info("threads: %d -> %d (%d build(s) share %d core(s))", self.threads, n, self.builds, self.cores)
            self.threads = n
        return n

    def __call__(self, record=None, field_=None):
        """Training callback: re-balance (never asks to stop)."""
        self.apply()
        return None

    # ---- the claim ----------------------------------------------------------------------
    def __enter__(self) -> "ThreadShare":
        if self.fixed is None:
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
                tmp = self.claim.with_suffix(".tmp")
                tmp.write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                                           "cpus": sorted(self.cpus)}))
                os.replace(tmp, self.claim)
            except OSError as exc:     # no shared folder: decide alone
                log.warning("threads: cannot write the claim %s (%s); not sharing cores", self.claim, exc)
        n = self.apply()
        log.info("threads: torch and BLAS use %d thread(s) (%s)", n, self.describe())
        return self

    def __exit__(self, *exc) -> None:
        self.claim.unlink(missing_ok=True)

    def describe(self) -> str:
        if self.fixed is not None:
            return f"set by {self.source}"
        cap = f", capped by the Dask worker's {self.worker_threads}" if self.worker_threads else ""
        load = "" if self.load is None else f", machine load {self.load:.1f}"
        return f"{self.cores} usable core(s) shared by {self.builds} build(s){load}{cap}"

    def report(self) -> dict:
        """The build report's ``threads`` entry."""
        return {"torch": self.threads, "source": self.source or "shared", "usable_cores": self.cores,
                "builds_sharing": self.builds, "machine_load": self.load, "worker_threads": self.worker_threads,
                "changes": self.changes,
                "rule": self.describe()}


def _limit_blas(n: int) -> None:
    """The BLAS pools of the process (numpy's OpenBLAS) to ``n`` threads, via threadpoolctl."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=int(n), user_api="blas")
