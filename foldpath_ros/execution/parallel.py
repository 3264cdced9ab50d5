"""
Retiming of many paths at once, across worker processes.

Retiming is pure Python and numpy around ruckig (one 1-DoF call per speed zone): it holds the
GIL, so threads do not help, and a plan's paths are independent. :func:`retime_all` sends
them to a process pool of ``workers`` processes and returns the results in input order,
identical to retiming them one after another in this process (same function, same inputs;
the :class:`~foldpath_ros.execution.limits.Trajectory` objects come back pickled).
:func:`retime_all` is the simple form for offline use (evaluation, benchmarks): the
trajectories of the paths that retime, and how many did not.

The pools are shared by every ``Planner`` in the process (one per worker count), created on
first use with the ``spawn`` start method -- the node has DDS threads, and forking a process
with threads is unsafe -- and shut down at interpreter exit. A worker ignores SIGINT (Ctrl-C
in a terminal reaches the whole process group; the parent decides when to stop). If a pool
breaks (a worker killed), that plan is retimed in this process and the pool is replaced on
the next call: a broken pool never loses a plan.
"""

from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
import multiprocessing
import os
import signal
import threading
import time

from foldpath_ros.data.sampling import arc_length
from foldpath_ros.execution.limits import RetimeLimits
from foldpath_ros.execution.path_filter import smooth_path
from foldpath_ros.execution.retime import retime_path
import numpy as np

# Automatic worker count: one per CPU core, at most this many.
MAX_AUTO_WORKERS = 4
# A relaxed retry accepts this many times the deviation bound; a path it still refuses gets one
# last try, the same smoothed path with this many times the bound.
RELAX_DEVIATION = 2.0
LAST_RESORT_DEVIATION = 4.0
# How often (s) the waiting side checks the plan budget and cancellation.
POLL_PERIOD = 0.05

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


class _OverBudget(Exception):
    """Raised in a worker by SIGALRM when one path's retiming exceeds its budget."""


def _on_alarm(signum, frame):
    raise _OverBudget()


@dataclass
class Outcome:
    """The retiming of one path: its trajectory or why there is none, and what was relaxed."""

    # The retimed trajectory, or None.
    trajectory: object
    # Why there is no trajectory (None when there is one).
    reason: str
    # The poses the trajectory follows: the input path, or its relaxed version.
    path: np.ndarray
    # What was relaxed to retime it ('' when the path retimed as it came).
    relaxed: str = ''


def relax_smoothing(path_smoothing):
    """
    Return the smoothing (m) of a refused path's relaxed retry after a ``path_smoothing`` low-pass.

    Twice the low-pass, at least 2 cm: the planner's ``relax_retime`` and the coverage scoring
    retry a refused path with it (and :func:`relaxations`' looser bounds).
    """
    return 2.0 * max(path_smoothing, 0.01)


def relaxations(limits, sigma):
    """
    Return ``[(looser, note), ...]``: the limits of the relaxed retries, smoothed by ``sigma``.

    In the order they are tried on the path smoothed by ``sigma`` (m): the deviation bound
    :data:`RELAX_DEVIATION` times looser, then, for a path that still fails, a last resort
    :data:`LAST_RESORT_DEVIATION` times looser. ``note`` says each in words. A long raster
    whose U-turns the network samples a few centimetres apart can need the last one: the
    gun then strays from those turns by up to that bound (beyond the position smoothing's 3
    standard deviations, ``RetimeLimits.max_deviation``; 27.5 mm at the defaults), where
    refusing the path leaves its panel unpainted.
    """
    steps = []
    for factor, label in ((RELAX_DEVIATION, ''), (LAST_RESORT_DEVIATION, ', last resort')):
        looser = replace(limits, max_deviation=factor * limits.max_deviation)
        steps.append((looser, f'smoothed {1e3 * sigma:.0f} mm and max_deviation '
                              f'{1e3 * looser.max_deviation:.0f} mm{label}'))
    return steps


def _relaxations(path, limits, relax_sigma, fallback_deviation=0.0):
    """
    Yield ``(path, limits, note)``: the path as given, then its relaxed versions.

    ``relax_sigma`` > 0: smoothed by that much, with each of :func:`relaxations`' looser
    bounds in turn; else ``fallback_deviation`` (m) > the bound: the same path with that bound.
    """
    yield path, limits, ''
    if relax_sigma > 0:
        smoother = smooth_path(path, relax_sigma)
        for looser, note in relaxations(limits, relax_sigma):
            yield smoother, looser, note
    elif fallback_deviation > limits.max_deviation:
        looser = replace(limits, max_deviation=fallback_deviation)
        yield path, looser, f'max_deviation {1e3 * looser.max_deviation:.0f} mm'


def _retime_one(path, limits, budget=0.0, relax_sigma=0.0, fallback_deviation=0.0):
    """
    Return an :class:`Outcome` for one path (runs in a worker, or in-process).

    A path the retimer refuses is tried again relaxed (see :func:`_relaxations`). ``budget`` > 0
    (s) bounds the whole attempt with SIGALRM, which only works in a process's main thread:
    callers in other threads pass 0.
    """
    reasons = []
    if budget > 0:
        previous = signal.signal(signal.SIGALRM, _on_alarm)
        signal.setitimer(signal.ITIMER_REAL, budget)
    try:
        attempts = _relaxations(path, limits, relax_sigma, fallback_deviation)
        for attempt, attempt_limits, note in attempts:
            try:
                return Outcome(retime_path(attempt, attempt_limits), None, attempt, note)
            except ValueError as error:  # RetimeError is a ValueError too
                reasons.append(str(error) if not note else f'relaxed ({note}): {error}')
    except _OverBudget:
        reasons.append(f'retiming took more than {budget:g} s (retime_path_budget)')
    finally:
        if budget > 0:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, previous)
    return Outcome(None, '; '.join(reasons), path)


def retime_all(paths, limits=None, workers=1, fallback_deviation=0.02):
    """
    Retime ``paths`` (each ``(K, 6)`` metres); return ``(trajectories, skipped)``.

    A path the retimer rejects with ``limits`` (default ``RetimeLimits()``) is retried once
    with ``max_deviation`` relaxed to ``fallback_deviation`` metres (a coarsely sampled
    U-turn can make the smoothed path stray a few millimetres more than the default 5 mm); a
    path that still fails (too short, degenerate) is skipped. ``trajectories`` lists the
    retimed ones in input order, ``skipped`` counts the others. ``workers`` <= 1: in this
    process. (The planner's own retries, turns and splits are
    :func:`foldpath_ros.execution.order_and_retime`'s.)
    """
    limits = limits or RetimeLimits()
    outcomes = retime_many(paths, limits, workers, fallback_deviation=fallback_deviation)
    trajectories = [outcome.trajectory for outcome in outcomes if outcome.trajectory is not None]
    return trajectories, len(outcomes) - len(trajectories)


def retime_many(paths, limits, workers=1, path_budget=0.0, plan_budget=0.0, relax_sigma=0.0,
                cancelled=None, fallback_deviation=0.0):
    """
    Retime ``paths`` (each ``(T, 6)``) with ``limits``; return an :class:`Outcome` per path.

    ``path_budget`` (s, 0: none) cuts one path's retiming; it needs a worker process, so with
    a budget even ``workers`` = 1 retimes in one (spawned once, shared). ``plan_budget`` (s, 0:
    none) cuts the paths not finished when it runs out (a running one keeps its worker busy
    until its own budget ends). ``relax_sigma`` (m, 0: never) retries a refused path smoothed
    by that much with each of :func:`relaxations`' looser deviation bounds in turn; without
    it, ``fallback_deviation`` (m, 0: never) retries it with that deviation bound.
    ``cancelled()`` returning True stops waiting (the unfinished paths come back with reason
    'cancelled').
    """
    paths = [np.asarray(path, dtype=np.float64) for path in paths]
    started = time.monotonic()
    if (workers <= 1 and path_budget <= 0) or not paths:
        outcomes = []
        for path in paths:
            if plan_budget > 0 and time.monotonic() - started > plan_budget:
                outcomes.append(Outcome(None, _over_plan(plan_budget), path))
            elif cancelled is not None and cancelled():
                outcomes.append(Outcome(None, 'cancelled', path))
            else:
                outcomes.append(_retime_one(path, limits, 0.0, relax_sigma, fallback_deviation))
        return outcomes
    workers = max(1, workers)
    pool = _pool(workers)
    try:
        # Longest first: the pool's tail is then a short path, not a long one.
        order = sorted(range(len(paths)), key=lambda i: -arc_length(paths[i][:, :3])[-1])
        futures = {i: pool.submit(_retime_one, paths[i], limits, path_budget, relax_sigma,
                                  fallback_deviation) for i in order}
        outcomes = {}
        pending = set(futures.values())
        while pending:
            done, pending = wait(pending, timeout=POLL_PERIOD, return_when=FIRST_COMPLETED)
            late = plan_budget > 0 and time.monotonic() - started > plan_budget
            stop = cancelled is not None and cancelled()
            if (late or stop) and pending:
                for future in pending:
                    future.cancel()
                break
        for i, future in futures.items():
            if future.done() and not future.cancelled():
                outcomes[i] = future.result()
            else:
                reason = 'cancelled' if cancelled is not None and cancelled() else (
                    _over_plan(plan_budget))
                outcomes[i] = Outcome(None, reason, paths[i])
        return [outcomes[i] for i in range(len(paths))]
    except (BrokenProcessPool, RuntimeError, OSError):
        # A worker died or the pool cannot start: this plan in-process, a new pool next time.
        _discard(workers, pool)
        return [_retime_one(path, limits, 0.0, relax_sigma, fallback_deviation)
                for path in paths]


def _over_plan(plan_budget):
    return f'not retimed within {plan_budget:g} s (retime_plan_budget)'


def warm_up(workers):
    """Start the pool's ``workers`` processes and import the retimer in each (no-op for 1)."""
    if workers <= 1:
        return
    line = np.zeros((8, 6))
    line[:, 0] = np.linspace(0.0, 0.5, 8)
    line[:, 5] = 1.0
    retime_all([line] * workers, RetimeLimits(), workers)


def shutdown(terminate=False):
    """
    Shut every pool down (they also stop at interpreter exit).

    ``terminate``: end the worker processes at once instead of letting a running retime
    finish (the node's shutdown; nothing waits for their results any more).
    """
    with _LOCK:
        pools = list(_POOLS.values())
        _POOLS.clear()
    for pool in pools:
        if terminate:
            # ProcessPoolExecutor has no public way to stop a running task before 3.14.
            for process in list((getattr(pool, '_processes', None) or {}).values()):
                process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)


__all__ = ['Outcome', 'auto_workers', 'relaxations', 'retime_all', 'retime_many', 'warm_up',
           'shutdown']
