"""Tests for foldpath_ros.execution.ordering: known optima, brute force, query order, bad input."""

import itertools
import math

from foldpath_ros.execution.ordering import estimate_cell_time, ExecutionOrder, order_paths
from hypothesis import given, settings, strategies as st
import numpy as np
import pytest


def segment(start, end, count=5):
    """Return a straight path ``(count, 6)`` from ``start`` to ``end`` spraying down."""
    s = np.linspace(0.0, 1.0, count)[:, None]
    positions = (1 - s) * np.asarray(start, float) + s * np.asarray(end, float)
    return np.concatenate([positions, np.tile([0.0, 0.0, -1.0], (count, 1))], axis=1)


def transit(paths, indices, flips, home, return_home=False):
    """Independent transit distance (m) of an oriented sequence."""
    position = np.asarray(home, float)
    total = 0.0
    for index, flip in zip(indices, flips):
        path = paths[index][::-1] if flip else paths[index]
        total += float(np.linalg.norm(path[0, :3] - position))
        position = path[-1, :3]
    if return_home:
        total += float(np.linalg.norm(position - np.asarray(home, float)))
    return total


def brute_force(paths, home, return_home=False):
    """Optimal transit by enumerating every order and every direction."""
    best = math.inf
    for order in itertools.permutations(range(len(paths))):
        for flips in itertools.product([False, True], repeat=len(paths)):
            best = min(best, transit(paths, order, flips, home, return_home))
    return best


def parallel_passes(count, length=0.8, pitch=0.05, seed=0):
    """Parallel passes along x, all drawn left to right, in shuffled query order."""
    passes = [segment([0.0, k * pitch, 0.0], [length, k * pitch, 0.0]) for k in range(count)]
    order = np.random.default_rng(seed).permutation(count)
    return [passes[k] for k in order], order


@pytest.mark.parametrize('count', [6, 25])
def test_parallel_passes_give_the_boustrophedon(count):
    # From a home just before the first pass's start, the optimum runs pass 0 forward, then
    # each next pass back the other way: transit = 0.1 + (count - 1) * pitch. Any other
    # order or direction crosses at least one pass length more.
    paths, shuffled = parallel_passes(count)
    home = (-0.1, 0.0, 0.0)
    order = order_paths(paths, home=home)
    expected = 0.1 + (count - 1) * 0.05
    assert order.transit_distance == pytest.approx(expected, abs=1e-9)
    physical = shuffled[order.indices]  # pass number (row in y) of each ordered path
    np.testing.assert_array_equal(physical, np.arange(count))
    np.testing.assert_array_equal(order.reversed, np.arange(count) % 2 == 1)
    assert order.method == ('exact' if count <= 8 else 'local_search')
    assert transit(paths, order.indices, order.reversed, home) == pytest.approx(expected)
    np.testing.assert_allclose(order.transit_legs.sum(), order.transit_distance)


@pytest.mark.parametrize('count', [1, 2, 3, 4, 5])
@pytest.mark.parametrize('return_home', [False, True])
def test_exact_order_matches_brute_force(count, return_home):
    generator = np.random.default_rng(100 + count)
    for _ in range(3):
        paths = [segment(generator.uniform(-0.5, 0.5, 3), generator.uniform(-0.5, 0.5, 3))
                 for _ in range(count)]
        home = generator.uniform(-1, 1, 3)
        order = order_paths(paths, home=home, return_home=return_home)
        best = brute_force(paths, home, return_home)
        assert order.transit_distance == pytest.approx(best, abs=1e-9)
        assert transit(paths, order.indices, order.reversed, home,
                       return_home) == pytest.approx(best, abs=1e-9)
        assert sorted(order.indices.tolist()) == list(range(count))


def test_local_search_finds_the_optimum_of_small_random_layouts_mostly():
    # Heuristic, so not always optimal; on 5 random paths it is within 10 % of optimal always
    # and optimal in most layouts (8 of these 10).
    generator = np.random.default_rng(5)
    optimal = 0
    for _ in range(10):
        paths = [segment(generator.uniform(-0.5, 0.5, 3), generator.uniform(-0.5, 0.5, 3))
                 for _ in range(5)]
        order = order_paths(paths, exact_limit=0)
        best = brute_force(paths, (0, 0, 0))
        assert order.transit_distance <= 1.1 * best + 1e-9
        optimal += order.transit_distance <= best + 1e-9
    assert optimal >= 7


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), count=st.integers(0, 30),
       exact_limit=st.sampled_from([0, 8]))
def test_never_worse_than_query_order(seed, count, exact_limit):
    generator = np.random.default_rng(seed)
    paths = [segment(generator.uniform(-1, 1, 3), generator.uniform(-1, 1, 3),
                     int(generator.integers(1, 6))) for _ in range(count)]
    home = generator.uniform(-1, 1, 3)
    order = order_paths(paths, home=home, exact_limit=exact_limit)
    query = transit(paths, range(count), [False] * count, home)
    assert order.query_transit_distance == pytest.approx(query, abs=1e-9)
    assert order.transit_distance <= query + 1e-9
    assert order.transit_distance == pytest.approx(
        transit(paths, order.indices, order.reversed, home), abs=1e-9)
    assert sorted(order.indices.tolist()) == list(range(count))
    assert len(order.reversed) == count


def test_query_order_is_kept_when_already_optimal():
    # The passes already in boustrophedon order and direction: nothing to gain.
    paths = [segment([0, 0, 0], [1, 0, 0]), segment([1, 0.1, 0], [0, 0.1, 0])]
    order = order_paths(paths, home=(0, 0, 0))
    assert order.transit_distance == pytest.approx(0.1)
    assert order.query_transit_distance == pytest.approx(0.1)
    np.testing.assert_array_equal(order.indices, [0, 1])
    np.testing.assert_array_equal(order.reversed, [False, False])


def test_zero_and_one_paths():
    empty = order_paths([])
    assert isinstance(empty, ExecutionOrder)
    assert len(empty.indices) == 0 and len(empty.reversed) == 0
    assert empty.transit_distance == 0.0
    one = order_paths([segment([1, 0, 0], [3, 0, 0])], home=(4, 0, 0))
    np.testing.assert_array_equal(one.indices, [0])
    np.testing.assert_array_equal(one.reversed, [True])  # its end is nearer home
    assert one.transit_distance == pytest.approx(1.0)


def test_return_home_counts_the_way_back():
    paths = [segment([1, 0, 0], [2, 0, 0])]
    order = order_paths(paths, home=(0, 0, 0), return_home=True)
    assert order.transit_distance == pytest.approx(3.0)
    assert len(order.transit_legs) == 2


def test_oriented_returns_paths_in_execution_order():
    paths = [segment([1, 0, 0], [2, 0, 0]), segment([0.5, 0, 0], [0.1, 0, 0])]
    order = order_paths(paths, home=(0, 0, 0))
    oriented = order.oriented(paths)
    np.testing.assert_allclose(oriented[0][0, :3], [0.1, 0, 0])
    np.testing.assert_allclose(oriented[1][0, :3], [1, 0, 0])
    assert order.transit_distance == pytest.approx(0.1 + 0.5)


@pytest.mark.parametrize('home, match', [((0, 0), 'home'), ((0, math.nan, 0), 'home'),
                                         ('abc', 'home')])
def test_bad_home(home, match):
    with pytest.raises(ValueError, match=match):
        order_paths([segment([0, 0, 0], [1, 0, 0])], home=home)


def test_bad_paths_name_the_path():
    good = segment([0, 0, 0], [1, 0, 0])
    broken = good.copy()
    broken[2, 0] = math.nan
    with pytest.raises(ValueError, match='path 1 has non-finite'):
        order_paths([good, broken])
    with pytest.raises(ValueError, match=r'path 0 must have shape'):
        order_paths([np.zeros(6)])
    with pytest.raises(ValueError, match=r'path 0 must have shape'):
        order_paths([np.zeros((0, 6))])
    with pytest.raises(ValueError, match='exact_limit'):
        order_paths([good], exact_limit=30)


def test_estimate_cell_time():
    # 2 s + 3 s of painting, 1.5 m of transit at 0.5 m/s: 8 s.
    assert estimate_cell_time([2.0, 3.0], 1.5, 0.5) == pytest.approx(8.0)
    assert estimate_cell_time([], 0.0, 1.0) == 0.0
    for bad in ([[-1.0], 1.0, 1.0], [[math.nan], 1.0, 1.0], [[1.0], -1.0, 1.0],
                [[1.0], 1.0, 0.0], [[1.0], 1.0, math.inf], [[1.0], 'x', 1.0]):
        with pytest.raises(ValueError):
            estimate_cell_time(*bad)
