"""
A plan's paths from network candidates to ordered, retimed trajectories, in bounded time.

:func:`suppress_duplicates` drops a candidate that repeats a more confident one (two queries
predicting the same stroke: its mean distance to the other, in either direction, below
``duplicate_distance``; or two rasters of one face a few centimetres out of phase: more than
``duplicate_overlap`` of its points within ``duplicate_distance`` of the other's, spraying the
same way), so the retimer never spends time on it and the gun never paints a stroke twice.
:func:`order_and_retime` orders the survivors for execution once, retimes each one in its
execution direction (``foldpath_ros.execution.parallel.retime_many``: a per-path and a
per-plan time budget; a path the retimer refuses is retried smoothed, with a twice and then,
as a last resort, four times looser deviation bound, and then all of it again the other way
round, in its place in the order) and leaves out a path without a trajectory (the rest keep
their order, so no path that retimed is retimed again). Every
candidate left out comes back with its query and the reason, for the log, the diagnostics
and the ``replan`` answer.
"""
from dataclasses import dataclass, field
import time

from foldpath_ros.data.sampling import arc_length, resample_path
from foldpath_ros.execution.limits import FLIP_REASON, MAX_DIRECTION_STEP
from foldpath_ros.execution.ordering import order_paths
from foldpath_ros.execution.parallel import Outcome, relax_smoothing, relaxations, retime_many
from foldpath_ros.execution.path_filter import smooth_path
from foldpath_ros.execution.surface_snap import neighbour_pairs
import numpy as np

# The planner's defaults of duplicate_distance (m) and duplicate_overlap; scoring uses them too.
DEFAULT_DUPLICATE_DISTANCE = 0.03
DEFAULT_DUPLICATE_OVERLAP = 0.5
# Points per path compared by the mean-distance duplicate test (uniform in arc length).
COMPARE_POINTS = 32
# The overlap test's points: one per centimetre of path, between these counts.
OVERLAP_SPACING = 0.01
OVERLAP_POINTS = (16, 2048)
# Two poses (or two paths, on average) spray the same way when their directions differ by
# less than this (degrees).
OVERLAP_ANGLE_DEG = 30.0
_SAME_WAY_COS = float(np.cos(np.radians(OVERLAP_ANGLE_DEG)))
# Pieces of a split path shorter than this (m) are not painted.
MIN_PIECE_LENGTH = 0.01


@dataclass
class Retimed:
    """The ordered, retimed paths of a plan and what was left out."""

    # Candidate index per executed path, in execution order, (K,).
    indices: np.ndarray
    # Whether each executed path runs reversed, (K,).
    flipped: np.ndarray
    # The poses each trajectory follows (T, 6), in execution order.
    paths: list
    # The execution.Trajectory per executed path.
    trajectories: list
    # Metres travelled between paths (ordering.order_paths).
    transit: float
    # Milliseconds spent ordering (the rest of the call is retiming).
    order_ms: float
    # (candidate index, reason) of every candidate left out after retiming was tried.
    dropped: list = field(default_factory=list)
    # (candidate index, how) of executed paths retimed only once relaxed or turned round.
    relaxed: list = field(default_factory=list)
    # Duplicates tried in place of a stroke whose first prediction did not retime.
    promoted: list = field(default_factory=list)
    # Candidate index of each executed path (a piece of a split path: its parent's).
    origins: np.ndarray = None
    # (candidate index, pieces) of paths split where the spray direction flips.
    split: list = field(default_factory=list)


def _resampled(path):
    return resample_path(path, np.linspace(-1.0, 1.0, COMPARE_POINTS))


def _same_way(a, b):
    """
    Return whether poses ``a`` and ``b`` ``(K, 6)`` spray the same way on average.

    Within ``OVERLAP_ANGLE_DEG``: the two sides of a thin board are different strokes.
    """
    return np.einsum('ij,ij->i', a[:, 3:], b[:, 3:]).mean() > _SAME_WAY_COS


def _dense(path):
    """Return ``path`` resampled about 1 cm apart in arc length ``(M, 6)``, unit directions."""
    length = float(arc_length(path[:, :3])[-1])
    count = int(np.clip(np.ceil(length / OVERLAP_SPACING), *OVERLAP_POINTS))
    return resample_path(path, np.linspace(-1.0, 1.0, count))


class _Overlap:
    """One candidate for the overlap test: its dense points, their KD-tree, its padded box."""

    def __init__(self, path, radius):
        from scipy.spatial import cKDTree

        self.points = _dense(path)  # (M, 6)
        self.tree = cKDTree(self.points[:, :3])
        self.radius = radius
        self.low = self.points[:, :3].min(axis=0) - radius  # (3,)
        self.high = self.points[:, :3].max(axis=0) + radius  # (3,)

    def share_near(self, other, at_most):
        """
        Return the share of this path's points near a same-way point of ``other``.

        Near: within ``radius``; same-way: spray directions within ``OVERLAP_ANGLE_DEG``.
        0.0 when a bound (the share of points inside ``other``'s padded box) shows it is at
        most ``at_most``; the bound skips the neighbour search for paths on other faces.
        """
        positions = self.points[:, :3]
        inside = np.all((positions >= other.low) & (positions <= other.high), axis=1)  # (M,)
        if inside.mean() <= at_most:
            return 0.0
        rows = np.flatnonzero(inside)
        owners, partners = neighbour_pairs(other.tree, positions[rows], self.radius)
        owners = rows[owners]  # (K,) this path's row of each neighbour pair
        same_way = np.einsum('ij,ij->i', self.points[owners, 3:], other.points[partners, 3:])
        hit = np.zeros(len(positions), dtype=bool)
        hit[owners[same_way > _SAME_WAY_COS]] = True
        return float(hit.mean())


def suppress_duplicates(candidates, distance, overlap=1.0):
    """
    Return ``(kept, duplicates)`` over ``candidates`` (paths ``(T, 6)``, most confident first).

    ``kept`` lists the indices kept; ``duplicates`` ``(index, of, reason)`` for each candidate
    dropped as a repeat of the kept candidate ``of``, because

    * its mean point distance to ``of`` (compared uniformly in arc length, forward or
      reversed, where their spray directions agree within 30 degrees on average) is below
      ``distance`` (two predictions of one stroke), or
    * more than ``overlap`` of its points lie within ``distance`` of a point of ``of`` whose
      spray direction is within 30 degrees of theirs (it repaints ``of``'s band: for example
      two rasters of one face out of phase). ``overlap`` 1 turns this test off.

    ``distance`` 0 keeps all.
    """
    if distance <= 0 or len(candidates) < 2:
        return list(range(len(candidates))), []
    paths = [np.asarray(path, dtype=np.float64) for path in candidates]
    samples = [_resampled(path) for path in paths]
    overlaps = {}  # candidate -> _Overlap, built when first compared

    def overlap_of(index):
        if index not in overlaps:
            overlaps[index] = _Overlap(paths[index], distance)
        return overlaps[index]

    kept, duplicates = [], []
    for index, points in enumerate(samples):
        best, closest = None, np.inf
        for other in kept:
            for order in (points, points[::-1]):  # either direction
                if _same_way(order, samples[other]):
                    gap = np.linalg.norm(order[:, :3] - samples[other][:, :3], axis=1).mean()
                    if gap < closest:
                        best, closest = other, gap
        if best is not None and closest < distance:
            duplicates.append((index, best, f'mean distance {1e3 * closest:.1f} mm < '
                               'duplicate_distance'))
            continue
        if overlap < 1.0 and kept:
            shares = [overlap_of(index).share_near(overlap_of(other), overlap) for other in kept]
            most = int(np.argmax(shares))
            if shares[most] > overlap:
                duplicates.append((index, kept[most], f'{shares[most]:.0%} of its points within '
                                   f'{1e3 * distance:.0f} mm of that path, spraying the same '
                                   f'way > duplicate_overlap {overlap:g}'))
                continue
        kept.append(index)
    return kept, duplicates


def spare_duplicates(duplicates):
    """
    Return ``{of: [index, ...]}``: each kept candidate's duplicates, most confident first.

    ``duplicates`` as :func:`suppress_duplicates` returns them; the result is
    :func:`order_and_retime`'s ``alternates``.
    """
    spares = {}
    for index, of, _ in duplicates:
        spares.setdefault(of, []).append(index)
    return spares


def _transit(paths, home):
    """Return the straight-line transit (m): home -> first start, each end -> next start."""
    points = [np.asarray(home, dtype=np.float64)]
    total = 0.0
    for path in paths:
        total += float(np.linalg.norm(path[0, :3] - points[-1]))
        points.append(path[-1, :3])
    return total


def split_at_flips(path, max_step):
    """
    Return the pieces of ``path`` ``(T, 6)`` between spray-direction flips (> ``max_step`` rad).

    A network path sometimes turns its spray direction over between two poses (it painted
    two faces); the retimer refuses such a path whole, but each side is a paintable stroke.
    Pieces shorter than :data:`MIN_PIECE_LENGTH` or with fewer than 2 poses are left out.
    """
    directions = path[:, 3:] / np.maximum(np.linalg.norm(path[:, 3:], axis=1, keepdims=True),
                                          1e-12)
    cosines = np.einsum('ij,ij->i', directions[1:], directions[:-1])  # (T-1,)
    cuts = np.flatnonzero(cosines < np.cos(max_step)) + 1
    pieces = []
    for piece in np.split(path, cuts):
        length = float(np.linalg.norm(np.diff(piece[:, :3], axis=0), axis=1).sum())
        if len(piece) >= 2 and length >= MIN_PIECE_LENGTH:
            pieces.append(piece.copy())
    return pieces


def _insert(sequence, candidates, index, home):
    """Insert candidate ``index`` where (and in the direction) it adds the least transit."""
    path = candidates[index]
    ends = [np.asarray(home, dtype=np.float64)]
    for other, flip in sequence:
        ends.append(candidates[other][0 if flip else -1, :3])
    starts = [candidates[other][-1 if flip else 0, :3] for other, flip in sequence]
    best = None
    for position in range(len(sequence) + 1):
        before = ends[position]
        after = starts[position] if position < len(sequence) else None
        for flip in (False, True):
            entry, exit_ = (path[-1, :3], path[0, :3]) if flip else (path[0, :3], path[-1, :3])
            cost = np.linalg.norm(entry - before)
            if after is not None:
                cost += np.linalg.norm(after - exit_) - np.linalg.norm(after - before)
            if best is None or cost < best[0]:
                best = (cost, position, flip)
    sequence.insert(best[1], (int(index), bool(best[2])))


def _retryable(reason):
    """Whether a refused path may be tried again: not cut by a time budget, not cancelled."""
    return 'budget)' not in reason and 'cancelled' not in reason


def _note(relaxed, turned):
    """Say how a path was retimed unlike the order planned it: relaxed, turned round, both."""
    return '; '.join(part for part in ('the other way round' if turned else '', relaxed) if part)


def order_and_retime(candidates, live, settings, workers, cancelled=None, alternates=None):
    """
    Order ``candidates[i]`` for ``i`` in ``live`` and retime them; return :class:`Retimed`.

    The order (``ordering.order_paths``) is computed once; a path without a trajectory
    leaves it (the others keep their place and direction, so no path that retimed is
    retimed again), and
    when ``alternates[i]`` lists duplicates of a dropped ``i`` (most confident first), the
    first one is inserted where it adds the least transit, so a stroke is lost only when none
    of its predictions retimes. Each round retimes every new path as it is, then, with what
    is left of the budget, the refused ones relaxed (``relax_retime``); a path still refused
    is turned round in its place (the retimer's fits differ with the direction a path runs;
    only its transits change; ``relaxed`` then says "the other way round") and tried the same
    ways again before it is left out. The
    relaxed retries come first: on the ninth shelves model's refused rasters the smoothed one
    painted more than the other way round as it came, which the local speed caps slowed to a
    crawl. The retiming budgets
    of ``settings`` bound the whole call: paths still unretimed when the plan budget runs out
    are cut.
    """
    candidates = list(candidates)
    origins = {}  # piece index -> the candidate it was split from
    split = []
    limits = settings.limits
    relax = relax_smoothing(settings.path_smoothing) if settings.relax_retime else 0.0
    steps = relaxations(limits, relax) if relax > 0 else []
    budget = settings.retime_plan_budget
    over = f'not retimed within {budget:g} s (retime_plan_budget)'
    spares = {index: list(others) for index, others in (alternates or {}).items()}
    promoted = []
    retimed, dropped = {}, {}
    turned = {}  # candidate index -> why it was refused the way the order first ran it
    started = time.monotonic()

    def run(paths, run_limits):
        remaining = budget - (time.monotonic() - started) if budget > 0 else 0.0
        if budget > 0 and remaining <= 0:
            return [Outcome(None, over, path) for path in paths]
        outcomes = retime_many(paths, run_limits, workers, settings.retime_path_budget,
                               max(remaining, 1e-3) if budget > 0 else 0.0, 0.0, cancelled)
        for outcome in outcomes:
            if outcome.trajectory is None and 'retime_plan_budget' in outcome.reason:
                outcome.reason = over
        return outcomes

    clock = time.perf_counter()
    live = list(live)
    sequence = []
    if live:
        order = order_paths([candidates[i] for i in live], home=settings.home)
        sequence = [(int(live[i]), bool(flip)) for i, flip in zip(order.indices, order.reversed)]
    order_ms = (time.perf_counter() - clock) * 1e3
    while True:
        missing = [key for key in sequence if key not in retimed]
        if not missing:
            break
        paths = [candidates[index][::-1].copy() if flip else candidates[index]
                 for index, flip in missing]
        for key, outcome in zip(missing, run(paths, limits)):
            retimed[key] = outcome
        # a path cut for time (or cancelled) is not retried
        retry = [key for key in missing if retimed[key].trajectory is None
                 and _retryable(retimed[key].reason)]
        smoother = {key: smooth_path(retimed[key].path, relax) for key in retry} if steps else {}
        # each of relaxations()' looser bounds for the paths the last one refused (the chain
        # parallel._relaxations tries one path at a time, here in batches)
        for looser, note in steps:
            if not retry:
                break
            again = []
            for key, outcome in zip(retry, run([smoother[key] for key in retry], looser)):
                if outcome.trajectory is not None:
                    outcome.relaxed = note
                    retimed[key] = outcome
                    continue
                retimed[key].reason += f'; relaxed ({note}): {outcome.reason}'
                if _retryable(outcome.reason):
                    again.append(key)
            retry = again
        failed = [key for key in missing if retimed[key].trajectory is None]
        # refused for its geometry (not cut for time, not a flip to split): the other way round
        spent = budget > 0 and time.monotonic() - started >= budget
        turn = set() if spent else {
            key for key in failed if key[0] not in turned and _retryable(retimed[key].reason)
            and FLIP_REASON not in retimed[key].reason}
        for key in turn:
            turned[key[0]] = retimed[key].reason
        failed = [key for key in failed if key not in turn]
        sequence = [(index, not flip) if (index, flip) in turn else (index, flip)
                    for index, flip in sequence if (index, flip) not in failed]
        for key in failed:
            if key[0] in turned:  # both ways refused: both reasons
                retimed[key].reason = (f'{turned[key[0]]}; the other way round: '
                                       f'{retimed[key].reason}')
        clock = time.perf_counter()
        for key in failed:
            pieces = []
            if FLIP_REASON in retimed[key].reason:
                pieces = split_at_flips(retimed[key].path, MAX_DIRECTION_STEP)
            if len(pieces) < 1:
                dropped[origins.get(key[0], key[0])] = retimed[key].reason
                continue
            split.append((origins.get(key[0], key[0]), len(pieces)))
            for piece in pieces:
                origins[len(candidates)] = origins.get(key[0], key[0])
                candidates.append(piece)
                _insert(sequence, candidates, len(candidates) - 1, settings.home)
        for index, _ in failed:
            if spares.get(index) and not (budget > 0 and time.monotonic() - started >= budget):
                spare = spares[index].pop(0)
                spares[spare] = spares.pop(index)
                promoted.append(spare)
                _insert(sequence, candidates, spare, settings.home)
        order_ms += (time.perf_counter() - clock) * 1e3
    chosen = [retimed[key] for key in sequence]
    paths = [outcome.path for outcome in chosen]
    executed = {origins.get(index, index) for index, _ in sequence}
    dropped = {index: reason for index, reason in dropped.items() if index not in executed}
    return Retimed(
        origins=np.array([origins.get(index, index) for index, _ in sequence], dtype=np.int64),
        split=split,
        indices=np.array([index for index, _ in sequence], dtype=np.int64),
        flipped=np.array([flip for _, flip in sequence], dtype=bool), paths=paths,
        trajectories=[outcome.trajectory for outcome in chosen],
        transit=_transit(paths, settings.home), order_ms=order_ms,
        dropped=sorted(dropped.items()),
        relaxed=[(origins.get(key[0], key[0]), _note(retimed[key].relaxed, key[0] in turned))
                 for key in sequence if retimed[key].relaxed or key[0] in turned],
        promoted=promoted)
