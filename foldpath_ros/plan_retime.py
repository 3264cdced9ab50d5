"""
A plan's paths from network candidates to ordered, retimed trajectories, in bounded time.

:func:`suppress_duplicates` drops a candidate that repeats a more confident one (two queries
predicting the same stroke: its mean distance to the other, in either direction, below
``duplicate_distance``), so the retimer never spends time on it and the gun never paints a
stroke twice. :func:`order_and_retime` orders the survivors for execution, retimes each one in
its execution direction (``foldpath_ros.parallel.retime_many``: a per-path and a per-plan
time budget, one relaxed retry for a path the retimer refuses) and, when a path has no
trajectory, re-orders the rest. Every candidate left out comes back with its query and the
reason, for the log, the diagnostics and the ``replan`` answer.
"""
from dataclasses import dataclass, field
import time

from foldpath_ros.data.sampling import resample_path
import numpy as np

# Points per path compared by the duplicate test (uniform in arc length).
COMPARE_POINTS = 32


@dataclass
class Retimed:
    """The ordered, retimed paths of a plan and what was left out."""

    # Candidate index per executed path, in execution order, (K,).
    indices: np.ndarray
    # Whether each executed path runs reversed, (K,).
    flipped: np.ndarray
    # The poses each trajectory follows (T, 6), in execution order.
    paths: list
    # The retime.Trajectory per executed path.
    trajectories: list
    # Metres travelled between paths (ordering.order_paths).
    transit: float
    # Milliseconds spent ordering (the rest of the call is retiming).
    order_ms: float
    # (candidate index, reason) of every candidate left out after retiming was tried.
    dropped: list = field(default_factory=list)
    # (candidate index, what was relaxed) of executed paths retimed only once relaxed.
    relaxed: list = field(default_factory=list)
    # Duplicates tried in place of a stroke whose first prediction did not retime.
    promoted: list = field(default_factory=list)


def _resampled(path):
    return resample_path(path, np.linspace(-1.0, 1.0, COMPARE_POINTS))[:, :3]


def suppress_duplicates(candidates, distance):
    """
    Return ``(kept, duplicates)`` over ``candidates`` (paths ``(T, 6)``, most confident first).

    ``kept`` lists the indices kept; ``duplicates`` ``(index, of, mean distance m)`` for each
    candidate dropped because its mean point distance to the kept candidate ``of`` (compared
    uniformly in arc length, forward or reversed) is below ``distance``. 0 keeps all.
    """
    if distance <= 0 or len(candidates) < 2:
        return list(range(len(candidates))), []
    samples = [_resampled(np.asarray(path, dtype=np.float64)) for path in candidates]
    kept, duplicates = [], []
    for index, points in enumerate(samples):
        best, closest = None, np.inf
        for other in kept:
            forward = np.linalg.norm(points - samples[other], axis=1).mean()
            backward = np.linalg.norm(points[::-1] - samples[other], axis=1).mean()
            gap = min(forward, backward)
            if gap < closest:
                best, closest = other, gap
        if best is not None and closest < distance:
            duplicates.append((index, best, float(closest)))
        else:
            kept.append(index)
    return kept, duplicates


def order_and_retime(candidates, live, settings, workers, cancelled=None, alternates=None):
    """
    Order ``candidates[i]`` for ``i`` in ``live`` and retime them; return :class:`Retimed`.

    A path without a trajectory is dropped and the rest re-ordered (retimes are cached per
    direction); when ``alternates[i]`` lists duplicates of a dropped ``i`` (most confident
    first), the first one takes its place, so a stroke is lost only when none of its
    predictions retimes. The retiming budgets of ``settings`` bound the whole call: once the
    plan budget is spent, paths still unretimed are cut rather than retimed.
    """
    from foldpath_ros.ordering import order_paths
    from foldpath_ros.parallel import retime_many

    limits = settings.retime_limits()
    relax = 2.0 * max(settings.path_smoothing, 0.01) if settings.relax_retime else 0.0
    live = list(live)
    spares = {index: list(others) for index, others in (alternates or {}).items()}
    promoted = []
    retimed, dropped = {}, {}
    order_ms = 0.0
    started = time.monotonic()
    while True:
        clock = time.perf_counter()
        if live:
            order = order_paths([candidates[i] for i in live], home=settings.home)
            indices = np.array([live[i] for i in order.indices], dtype=np.int64)
            flags = np.asarray(order.reversed, dtype=bool)
            transit = float(order.transit_distance)
        else:
            indices, flags, transit = np.zeros(0, np.int64), np.zeros(0, bool), 0.0
        order_ms += (time.perf_counter() - clock) * 1e3
        keys = [(int(index), bool(flip)) for index, flip in zip(indices, flags)]
        missing = [key for key in keys if key not in retimed]
        budget = settings.retime_plan_budget
        remaining = budget - (time.monotonic() - started) if budget > 0 else 0.0
        if budget > 0 and remaining <= 0:
            outcomes = [None] * len(missing)
        else:
            paths = [candidates[index][::-1].copy() if flip else candidates[index]
                     for index, flip in missing]
            outcomes = retime_many(paths, limits, workers, settings.retime_path_budget,
                                   max(remaining, 1e-3) if budget > 0 else 0.0, relax,
                                   cancelled)
        for key, outcome in zip(missing, outcomes):
            retimed[key] = outcome
            if outcome is None:
                dropped[key[0]] = f'not retimed within {budget:g} s (retime_plan_budget)'
            elif outcome.trajectory is None:
                dropped[key[0]] = outcome.reason
        failed = {index for index, flip in keys
                  if retimed[(index, flip)] is None or retimed[(index, flip)].trajectory is None}
        if not failed:
            break
        live = [i for i in live if i not in failed]
        for index in sorted(failed):
            if spares.get(index) and not (budget > 0 and time.monotonic() - started >= budget):
                spare = spares[index].pop(0)
                spares[spare] = spares.pop(index)
                promoted.append(spare)
                live.append(spare)
    chosen = [retimed[key] for key in keys]
    return Retimed(
        indices=indices, flipped=flags, paths=[outcome.path for outcome in chosen],
        trajectories=[outcome.trajectory for outcome in chosen], transit=transit,
        order_ms=order_ms, dropped=sorted(dropped.items()),
        relaxed=[(key[0], retimed[key].relaxed) for key in keys if retimed[key].relaxed],
        promoted=promoted)
