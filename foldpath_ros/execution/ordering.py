"""
Execution order of spray paths: which path the gun paints next, and in which direction.

The network returns paths in query order, which means nothing to the robot. :func:`order_paths`
chooses an order and a direction for each path that minimise the gun's transit -- the straight
distance from ``home`` to the first path's start, then from each path's end to the next one's
start (and back home if asked) -- a travelling-salesman path over oriented segments:

- up to ``exact_limit`` paths (default 8): exact dynamic programming over (visited set, last
  path, its direction), ``O(2^n n^2)``, vectorised over the last path;
- more: nearest neighbour from ``home`` (either end of any unvisited path), then local search
  to a local optimum with 2-opt (reverse a block of the sequence, flipping each path in it; a
  block of one flips a single path) and or-opt (move a block of 1-3 paths elsewhere, in either
  direction), each move picked as the best over all candidates, evaluated with numpy.

The result is never worse than the query order with the paths as given: if it were, the query
order is returned. :func:`estimate_cell_time` turns path durations and transit into the cell
time the owner pays for.
"""

from dataclasses import dataclass
import math

import numpy as np

# Local search stops after this many improving moves per path (a safety bound; a local optimum
# is normally reached far earlier).
MAX_MOVES_PER_PATH = 50
# Or-opt moves blocks of up to this many consecutive paths.
OR_OPT_BLOCK = 3
# Improvements below this (m) are not moves (rounding).
IMPROVEMENT_EPS = 1e-12


@dataclass(frozen=True)
class ExecutionOrder:
    """
    The order in which to paint the paths.

    ``indices`` (K,) int: the input paths in execution order. ``reversed`` (K,) bool, per
    ordered path: run it from its last pose to its first. ``transit_distance`` (m): total
    straight-line gun travel between paths, from ``home`` (and back to it if
    ``return_home``). ``transit_legs`` (K,) m (K+1 with ``return_home``): the leg before each
    ordered path. ``query_transit_distance`` (m): the same for the query order as given.
    ``method``: 'exact', 'local_search', 'query' (query order was no worse) or 'trivial'.
    """

    indices: np.ndarray
    reversed: np.ndarray  # noqa: A003 (the contract name)
    transit_distance: float
    transit_legs: np.ndarray
    query_transit_distance: float
    method: str

    def oriented(self, paths):
        """Return ``paths`` in execution order, reversed where ``reversed`` says (copies)."""
        return [np.asarray(paths[index])[::-1].copy() if flip else np.asarray(paths[index])
                for index, flip in zip(self.indices, self.reversed)]


def _endpoints(paths):
    """Return the start and end deposition points of each path, ``(K, 3)`` each."""
    starts, ends = [], []
    for number, path in enumerate(paths):
        try:
            array = np.asarray(path, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f'path {number} is not a numeric array: {error}') from None
        if array.ndim != 2 or array.shape[1] < 3 or len(array) < 1:
            raise ValueError(f'path {number} must have shape (T, 6) with T >= 1, '
                             f'got {array.shape}')
        if not np.all(np.isfinite(array[:, :3])):
            raise ValueError(f'path {number} has non-finite positions')
        starts.append(array[0, :3])
        ends.append(array[-1, :3])
    return np.asarray(starts).reshape(-1, 3), np.asarray(ends).reshape(-1, 3)


def _legs(indices, flips, starts, ends, home, return_home):
    """Transit legs (m) of an oriented sequence: before each path (+ the way home)."""
    entry = np.where(flips[:, None], ends[indices], starts[indices])  # (K, 3)
    exit_ = np.where(flips[:, None], starts[indices], ends[indices])  # (K, 3)
    previous = np.concatenate([home[None], exit_[:-1]])  # (K, 3)
    legs = np.linalg.norm(entry - previous, axis=1)
    if return_home:
        legs = np.append(legs, np.linalg.norm(exit_[-1] - home))
    return legs


def _exact(starts, ends, home, return_home):
    """Optimal order by DP over (visited mask, last oriented path); return (indices, flips)."""
    count = len(starts)
    # Oriented path o = 2 i + f: entry/exit points; f = 1 runs path i reversed.
    entries = np.stack([starts, ends], axis=1).reshape(-1, 3)  # (2K, 3)
    exits = np.stack([ends, starts], axis=1).reshape(-1, 3)  # (2K, 3)
    transit = np.linalg.norm(exits[:, None, :] - entries[None, :, :], axis=2)  # (2K, 2K)
    bits = 1 << np.repeat(np.arange(count), 2)  # (2K,) owner bit of each oriented path
    oriented = np.arange(2 * count)
    full = (1 << count) - 1
    cost = np.full((1 << count, 2 * count), np.inf)
    parent = np.full((1 << count, 2 * count), -1, dtype=np.int64)
    cost[bits, oriented] = np.linalg.norm(entries - home, axis=1)
    masks = np.arange(1 << count)
    popcount = np.array([bin(mask).count('1') for mask in range(1 << count)])
    # Layer by layer (masks with the same number of paths); within a layer every
    # (new mask, target) pair has a single source mask, so plain assignment is exact.
    for size in range(1, count):
        layer = masks[popcount == size]  # (m,)
        total = cost[layer][:, :, None] + transit[None]  # (m, 2K from, 2K to)
        best_from = np.argmin(total, axis=1)  # (m, 2K)
        best = np.take_along_axis(total, best_from[:, None, :], axis=1)[:, 0, :]  # (m, 2K)
        open_ = (layer[:, None] & bits[None, :]) == 0  # (m, 2K)
        rows, targets = np.nonzero(open_)
        new_masks = layer[rows] | bits[targets]
        cost[new_masks, targets] = best[rows, targets]
        parent[new_masks, targets] = best_from[rows, targets]
    final = cost[full].copy()
    if return_home:
        final += np.linalg.norm(exits - home, axis=1)
    last = int(np.argmin(final))
    sequence = []
    mask = full
    while last >= 0:
        sequence.append(last)
        previous = int(parent[mask, last])
        mask &= ~int(bits[last])
        last = previous
    sequence.reverse()
    sequence = np.asarray(sequence, dtype=np.int64)
    return sequence // 2, (sequence % 2).astype(bool)


def _nearest_neighbour(starts, ends, home):
    """Greedy order: always the closest free path end; return (indices, flips)."""
    count = len(starts)
    points = np.concatenate([starts, ends])  # (2K,): path i starts at i, ends at K + i
    distance = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)  # (2K, 2K)
    reach = np.linalg.norm(points - home, axis=1)  # (2K,) from the current position
    indices, flips = [], []
    for _ in range(count):
        nearest = int(np.argmin(reach))
        index, flip = nearest % count, nearest >= count
        indices.append(index)
        flips.append(flip)
        exit_point = index if flip else count + index
        reach = distance[exit_point].copy()
        reach[[index, count + index]] = np.inf
        reach[np.asarray(indices)] = np.inf
        reach[count + np.asarray(indices)] = np.inf
    return np.asarray(indices, dtype=np.int64), np.asarray(flips, dtype=bool)


def _move_tables(distance, before, after, entry, exit_):
    """Distance tables of an oriented sequence (point ids, see :func:`_local_search`)."""
    return (distance[before][:, entry],  # (K+1, K) exit before p -> entry of q
            distance[before][:, exit_],  # (K+1, K) exit before p -> exit of q
            distance[exit_][:, after],  # (K, K+1) exit of p -> entry of position q
            distance[entry][:, after],  # (K, K+1) entry of p -> entry of position q
            distance[before, after])  # (K+1,) the leg into position p


def _best_2opt(tables):
    """Best block reversal [i..k] (each path in it flipped): return (gain, (i, k))."""
    _, before_exit, exit_after, entry_after, bridge = tables
    count = len(exit_after)
    positions = np.arange(count)
    # Legs (i-1 -> i) and (k -> k+1) become (i-1 -> exit of k) and (entry of i -> k+1).
    old = bridge[:-1, None] + exit_after[positions, positions + 1][None, :]
    new = before_exit[:-1, :] + entry_after[:, 1:]
    delta = np.where(positions[None, :] >= positions[:, None], new - old, np.inf)  # (K, K)
    spot = np.unravel_index(np.argmin(delta), delta.shape)
    return delta[spot], (int(spot[0]), int(spot[1]))


def _best_or_opt(tables, distance, before, after):
    """Best move of a block of 1..OR_OPT_BLOCK paths into another gap, either way round."""
    before_entry, before_exit, exit_after, entry_after, bridge = tables
    count = len(exit_after)
    gain, move = np.inf, None
    gaps = np.arange(count + 1)[None, :]  # (1, K+1): gap g lies between positions g-1 and g
    for length in range(1, min(OR_OPT_BLOCK, count - 1) + 1):
        first = np.arange(count - length + 1)  # (B,)
        last = first + length - 1
        removal = (bridge[first] + exit_after[last, last + 1]
                   - distance[before[first], after[last + 1]])  # (B,)
        valid = (gaps < first[:, None]) | (gaps > last[:, None] + 1)  # (B, K+1)
        forward = before_entry[:, first].T + exit_after[last, :] - bridge
        backward = before_exit[:, last].T + entry_after[first, :] - bridge
        for flip_block, insertion in ((False, forward), (True, backward)):
            delta = np.where(valid, insertion - removal[:, None], np.inf)  # (B, K+1)
            spot = np.unravel_index(np.argmin(delta), delta.shape)
            if delta[spot] < gain:
                gain = delta[spot]
                move = (int(spot[0]), length, int(spot[1]), flip_block)
    return gain, move


def _local_search(indices, flips, starts, ends, home, return_home):
    """
    Improve an oriented sequence to a local optimum; return (indices, flips).

    Best-improvement 2-opt until none improves, then the best or-opt move, then 2-opt again.
    """
    count = len(indices)
    indices, flips = indices.copy(), flips.copy()
    # Point table: 0 home, 1..K starts, K+1..2K ends, 2K+1 the open end (0 from anything).
    points = np.concatenate([home[None], starts, ends])  # (2K+1, 3)
    distance = np.zeros((2 * count + 2, 2 * count + 2))
    distance[:-1, :-1] = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    tail = 0 if return_home else 2 * count + 1
    for _ in range(MAX_MOVES_PER_PATH * count):
        entry = np.where(flips, 1 + count + indices, 1 + indices)  # (K,) point ids
        exit_ = np.where(flips, 1 + indices, 1 + count + indices)
        before = np.concatenate([[0], exit_])  # (K+1,) exit of position p-1 (home first)
        after = np.concatenate([entry, [tail]])  # (K+1,) entry of position p (tail last)
        tables = _move_tables(distance, before, after, entry, exit_)
        gain, move = _best_2opt(tables)
        if gain < -IMPROVEMENT_EPS:
            first, last = move
            indices[first:last + 1] = indices[first:last + 1][::-1].copy()
            flips[first:last + 1] = ~flips[first:last + 1][::-1]
            continue
        gain, move = _best_or_opt(tables, distance, before, after)
        if not gain < -IMPROVEMENT_EPS:
            break
        start, length, gap, flip_block = move
        block_indices = indices[start:start + length].copy()
        block_flips = flips[start:start + length].copy()
        if flip_block:
            block_indices, block_flips = block_indices[::-1], ~block_flips[::-1]
        rest_indices = np.delete(indices, np.arange(start, start + length))
        rest_flips = np.delete(flips, np.arange(start, start + length))
        at = gap if gap < start else gap - length
        indices = np.insert(rest_indices, at, block_indices)
        flips = np.insert(rest_flips, at, block_flips)
    return indices, flips


def order_paths(paths, home=(0.0, 0.0, 0.0), return_home=False, exact_limit=8):
    """
    Order ``paths`` (list of ``(T_i, 6)`` arrays, metres) for execution from ``home`` (3,) m.

    Minimises the straight-line transit between paths (each may run in either direction),
    ending at the last path (or back at ``home`` with ``return_home``). Exact for up to
    ``exact_limit`` paths, nearest neighbour + 2-opt/or-opt above; never worse than the query
    order. Returns an :class:`ExecutionOrder`; 0 paths give an empty order.
    """
    try:
        home = np.asarray(home, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as error:
        raise ValueError(f'home must be 3 coordinates (m): {error}') from None
    if home.shape != (3,) or not np.all(np.isfinite(home)):
        raise ValueError(f'home must be 3 finite coordinates (m), got {home.tolist()}')
    if isinstance(exact_limit, bool) or not isinstance(exact_limit, int) or not (
            0 <= exact_limit <= 12):
        raise ValueError(f'exact_limit must be an int in [0, 12], got {exact_limit!r}')
    starts, ends = _endpoints(list(paths))
    count = len(starts)
    query_indices = np.arange(count, dtype=np.int64)
    query_flips = np.zeros(count, dtype=bool)
    if count == 0:
        return ExecutionOrder(indices=query_indices, reversed=query_flips, transit_distance=0.0,
                              transit_legs=np.zeros(0), query_transit_distance=0.0,
                              method='trivial')
    query_legs = _legs(query_indices, query_flips, starts, ends, home, return_home)
    if count <= exact_limit:
        indices, flips = _exact(starts, ends, home, return_home)
        method = 'exact'
    else:
        indices, flips = _nearest_neighbour(starts, ends, home)
        indices, flips = _local_search(indices, flips, starts, ends, home, return_home)
        method = 'local_search'
    legs = _legs(indices, flips, starts, ends, home, return_home)
    if legs.sum() > query_legs.sum():
        indices, flips, legs, method = query_indices, query_flips, query_legs, 'query'
    return ExecutionOrder(indices=indices, reversed=flips, transit_distance=float(legs.sum()),
                          transit_legs=legs, query_transit_distance=float(query_legs.sum()),
                          method=method)


def estimate_cell_time(path_durations, transit_distance, travel_speed):
    """
    Return the estimated cell time (s): painting plus transit.

    ``path_durations``: durations (s) of the retimed paths (e.g. ``Trajectory.duration``);
    ``transit_distance`` (m): ``ExecutionOrder.transit_distance``; ``travel_speed`` (m/s): the
    gun's mean speed between paths. Cell time = sum of durations + transit / travel speed
    (transit at a constant mean speed; the arm's own accelerations are not modelled).
    """
    durations = np.asarray(path_durations, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(durations)) or np.any(durations < 0):
        raise ValueError(f'path_durations must be finite and >= 0 s, got {durations.tolist()}')
    for name, value, positive in (('transit_distance', transit_distance, False),
                                  ('travel_speed', travel_speed, True)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                             np.floating)):
            raise ValueError(f'{name} must be a number, got {value!r}')
        if not math.isfinite(value) or value < 0 or (positive and value == 0):
            relation = '> 0' if positive else '>= 0'
            raise ValueError(f'{name} must be finite and {relation}, got {value!r}')
    return float(durations.sum() + float(transit_distance) / float(travel_speed))
