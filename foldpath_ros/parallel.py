"""
Retiming of many paths at once, across worker processes.

Retiming is pure Python and numpy around ruckig (one 1-DoF call per speed zone): it holds the
GIL, so threads do not help, and a plan's paths are independent. :func:`retime_all` sends
them to a process pool of ``workers`` processes and returns the results in input order,
identical to retiming them one after another in this process (same function, same inputs;
the :class:`~foldpath_ros.retime.Trajectory` objects come back pickled).

The pools are shared by every ``Planner`` in the process (one per worker count), created on
first use with the ``spawn`` start method -- the node has DDS threads, and forking a process
with threads is unsafe -- and shut down at interpreter exit. A worker ignores SIGINT (Ctrl-C
in a terminal reaches the whole process group; the parent decides when to stop). If a pool
breaks (a worker killed), that plan is retimed in this process and the pool is replaced on
the next call: a broken pool never loses a plan.
"""

from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
import multiprocessing
import os
import signal
import threading

from foldpath_ros.data.sampling import arc_length
import numpy as np

# Automatic worker count: one per CPU core, at most this many.
MAX_AUTO_WORKERS = 4

_POOLS = {}
_LOCK = threading.Lock()


def auto_workers():
    """Return the worker count ``retime_workers = 0`` stands for (CPU cores, capped)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_AUTO_WORKERS))


def _ignore_sigint():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _pool(workers):
    with _LOCK:
        pool = _POOLS.get(workers)
        if pool is None:
            pool = ProcessPoolExecutor(max_workers=workers,
                                       mp_context=multiprocessing.get_context('spawn'),
                                       initializer=_ignore_sigint)
            _POOLS[workers] = pool
        return pool


def _discard(workers, pool):
    with _LOCK:
        if _POOLS.get(workers) is pool:
            del _POOLS[workers]
    pool.shutdown(wait=False, cancel_futures=True)


def _retime_one(path, limits):
    """Return ``(trajectory, None)`` or ``(None, reason)`` for one path (runs in a worker)."""
    from foldpath_ros.retime import retime_path

    try:
        return retime_path(path, limits), None
    except ValueError as error:  # RetimeError is a ValueError too
        return None, str(error)


def retime_all(paths, limits, workers=1):
    """
    Retime every path of ``paths`` (each ``(T, 6)``) with ``limits``.

    Returns a list, in input order, of ``(trajectory, None)`` or ``(None, reason)`` where the
    path cannot be retimed. ``workers`` <= 1, or fewer than two paths: in this process.
    """
    paths = [np.asarray(path, dtype=np.float64) for path in paths]
    if workers <= 1 or len(paths) < 2:
        return [_retime_one(path, limits) for path in paths]
    pool = _pool(workers)
    try:
        # Longest first: the pool's tail is then a short path, not a long one.
        order = sorted(range(len(paths)), key=lambda i: -arc_length(paths[i][:, :3])[-1])
        futures = {i: pool.submit(_retime_one, paths[i], limits) for i in order}
        return [futures[i].result() for i in range(len(paths))]
    except (BrokenProcessPool, RuntimeError, OSError):
        # A worker died or the pool cannot start: this plan in-process, a new pool next time.
        _discard(workers, pool)
        return [_retime_one(path, limits) for path in paths]


def warm_up(workers):
    """Start the pool's ``workers`` processes and import the retimer in each (no-op for 1)."""
    if workers <= 1:
        return
    from foldpath_ros.retime import RetimeLimits

    line = np.zeros((8, 6))
    line[:, 0] = np.linspace(0.0, 0.5, 8)
    line[:, 5] = 1.0
    retime_all([line] * workers, RetimeLimits(), workers)


def shutdown():
    """Shut every pool down (they also stop at interpreter exit)."""
    with _LOCK:
        pools = list(_POOLS.values())
        _POOLS.clear()
    for pool in pools:
        pool.shutdown(wait=True, cancel_futures=True)


__all__ = ['auto_workers', 'retime_all', 'warm_up', 'shutdown']
