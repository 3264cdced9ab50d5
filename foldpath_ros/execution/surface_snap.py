"""
Deposition points onto the scanned surface: each pose moved along its own spray direction.

The network places a deposition point about a centimetre in front of or behind the surface
(the unseen boxes of issue 12: a median of 6-12 mm), while the expert's points lie on it. The
scanned cloud says where the surface is. :func:`snap_to_surface` moves each pose of a path
along its spray direction ``d`` (never sideways, so the raster's pattern on the face is kept)
onto the nearest layer of cloud points around the line ``p + t d``:

* the cloud points within ``radius`` of the line and ``|t| <= max_offset`` of the pose
  are the surface the spray meets there;
* sorted by ``t``, they fall into layers wherever two neighbours are more than ``GAP``
  apart; the layer the gun meets first (smallest ``t``) is the surface (the far side of a
  shelf's 6-12 mm back panel, or a face beyond, is not chosen), and the pose moves to where
  its line meets the plane fitted to that layer's points (exact for a spray at an angle);
* a pose with fewer than ``MIN_POINTS`` such points (an overshoot past the part's edge,
  where the expert's raster turns in the air), or whose layer does not spread across the
  line both ways, is not one plane or is met more than 45 degrees off square (at an edge or
  a corner: the line runs along a side face, or meets two faces), keeps its place. A pose
  just inside a face's edge still lands on that face's plane.

``radius`` defaults to five times the cloud's median nearest-neighbour distance (at least
1 cm; about 20 points around the line), so a denser scan uses a narrower line. The
planner snaps before its low-pass filter, which smooths the steps between poses that moved
and poses that did not.
"""
import itertools

import numpy as np

#: The planner's (and the scoring's) largest move (m). The network's deposition points sit
#: 6-12 mm off a box's faces (issue 12's unseen boxes); 3 cm takes those in. The far side of
#: a board or panel within reach (shelves: 1.8-2.5 cm boards, 6-12 mm back panels) is a
#: separate layer (GAP) and never chosen. Measured on the procedural test split (the model
#: card's protocol, 50 parts per category), the shipped model: AP_DTW 73.6 / 80.1 / 28.0 /
#: 15.1 unsnapped, 77.9 / 80.2 / 33.4 / 15.7 snapped (cuboids / windows / shelves /
#: containers).
DEFAULT_MAX_OFFSET = 0.03
# Two surface points more than this apart along the line (m) lie on different layers.
GAP = 0.004
# A pose needs this many surface points around its line to move.
MIN_POINTS = 6
# The layer must be one plane: its points' RMS distance from the fitted plane along the line
# at most this (m). An edge or a corner mixes two faces.
MAX_RESIDUAL = 0.002
# The layer's points must spread across the line both ways: the standard deviation of their
# offsets along the narrowest direction at least this share of the radius (a full disk:
# 0.5; a strip of a face the line runs along: about 0).
SPREAD = 0.2
# The layer's plane must meet the line within this slope (tan of 45 degrees off square).
MAX_SLOPE = 1.0
# Ridge on the fitted slope (m^2 per point), so collinear points fall back to their mean t.
RIDGE = 1e-6
# The line's radius: this many times the cloud's median nearest-neighbour distance, at least
# MIN_RADIUS.
SPACING_FACTOR = 5.0
MIN_RADIUS = 0.01
# Points used to estimate the cloud's spacing.
SPACING_SAMPLES = 2000


class ScannedSurface:
    """A cloud ``(M, 3)`` metres as the surface to snap to: its KD-tree and point spacing."""

    def __init__(self, points, radius=None):
        """Index ``points``; ``radius`` (m) of the search line, default from the spacing."""
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3 or len(self.points) < 2:
            raise ValueError(f'points must have shape (M >= 2, 3), got {self.points.shape}')
        self.tree = cKDTree(self.points)
        if radius is None:
            step = max(1, len(self.points) // SPACING_SAMPLES)
            distances, _ = self.tree.query(self.points[::step], k=2)
            radius = max(SPACING_FACTOR * float(np.median(distances[:, 1])), MIN_RADIUS)
        self.radius = float(radius)


def neighbour_pairs(tree, points, radius):
    """
    Return ``(owner, found)``, the flattened ball query of ``points`` ``(T, 3)`` in ``tree``.

    ``owner`` ``(K,)`` is the row of ``points`` and ``found`` ``(K,)`` the tree row of each
    pair closer than ``radius`` (a ``scipy.spatial.cKDTree``), in no particular order.
    """
    near = tree.query_ball_point(points, radius, return_sorted=False)
    counts = np.fromiter(map(len, near), dtype=np.int64, count=len(near))  # (T,)
    owner = np.repeat(np.arange(len(near)), counts)
    found = np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64,
                        count=int(counts.sum()))
    return owner, found


def _first_layer(owner, along):
    """
    Return the indices of the points on each pose's first layer.

    ``owner`` ``(K,)`` the pose of each point, ``along`` ``(K,)`` its ``t``; a pose's points
    sorted by ``t`` start a new layer at every step above ``GAP``, and its first layer of at
    least ``MIN_POINTS`` points is the surface (a stray point in front, or the near edge of a
    face the spray meets at an angle, does not make a layer of its own).
    """
    if not len(owner):
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((along, owner))
    owner, along = owner[order], along[order]
    starts = np.r_[True, owner[1:] != owner[:-1]]  # (K,) first point of a pose
    layer = np.cumsum(starts | np.r_[False, np.diff(along) > GAP])  # (K,) one id per layer
    large = np.bincount(layer)[layer] >= MIN_POINTS  # (K,)
    first = np.full(owner.max() + 1, np.iinfo(np.int64).max)
    np.minimum.at(first, owner[large], layer[large])
    return order[large & (layer == first[owner])]


def _hits(owner, along, offsets, directions, max_offset, radius):
    """
    Return each pose's move ``t`` (m) to where its line meets its layer's plane, ``(T,)``.

    Per pose, ``t = t0 + g . l`` is fitted to its layer's points (``l``: a point's offset
    across the line), so a spray that meets the face at an angle still lands on it; ``t0`` is
    the hit. Poses with fewer than ``MIN_POINTS`` points move 0.
    """
    count = len(directions)
    helper = np.where(np.abs(directions[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    across_u = helper - np.sum(helper * directions, axis=1, keepdims=True) * directions
    across_u /= np.linalg.norm(across_u, axis=1, keepdims=True)
    across_v = np.cross(directions, across_u)  # (T, 3)
    u = np.einsum('ij,ij->i', offsets, across_u[owner])  # (K,)
    v = np.einsum('ij,ij->i', offsets, across_v[owner])
    columns = (np.ones_like(u), u, v)
    normal = np.empty((count, 3, 3))
    right = np.empty((count, 3))
    for i, a in enumerate(columns):
        right[:, i] = np.bincount(owner, weights=a * along, minlength=count)
        for j, b in enumerate(columns):
            normal[:, i, j] = np.bincount(owner, weights=a * b, minlength=count)
    squares = np.bincount(owner, weights=along * along, minlength=count)  # (T,)
    number = normal[:, 0, 0]
    moves = number >= MIN_POINTS
    shift = np.zeros(count)
    if moves.any():
        system = normal[moves] + RIDGE * number[moves, None, None] * np.diag([0.0, 1.0, 1.0])
        solution = np.linalg.solve(system, right[moves][:, :, None])[:, :, 0]  # (M, 3)
        # A layer that is not one plane (an edge or a corner: the top and a side face) or
        # one the line runs along, not through: no hit.
        rest = squares[moves] - 2.0 * np.einsum('ij,ij->i', solution, right[moves]) + \
            np.einsum('ij,ijk,ik->i', solution, normal[moves], solution)
        flat = np.sqrt(np.maximum(rest, 0.0) / number[moves]) <= MAX_RESIDUAL
        mean_u, mean_v = normal[moves, 0, 1] / number[moves], normal[moves, 0, 2] / number[moves]
        var_u = normal[moves, 1, 1] / number[moves] - mean_u ** 2
        var_v = normal[moves, 2, 2] / number[moves] - mean_v ** 2
        cov = normal[moves, 1, 2] / number[moves] - mean_u * mean_v
        narrowest = (var_u + var_v) / 2.0 - np.hypot((var_u - var_v) / 2.0, cov)
        # spread across the line both ways: not a strip of a face the line runs along
        spread = np.sqrt(np.maximum(narrowest, 0.0)) >= SPREAD * radius
        steep = np.hypot(solution[:, 1], solution[:, 2]) > MAX_SLOPE
        crossed = flat & spread & ~steep
        shift[np.flatnonzero(moves)[crossed]] = np.clip(solution[crossed, 0], -max_offset,
                                                        max_offset)
    return shift


def snap_to_surface(path, surface, max_offset):
    """
    Return ``path`` ``(T, 6)`` with its deposition points moved onto ``surface``.

    ``surface`` is a :class:`ScannedSurface`. Each point moves along its own spray direction
    by at most ``max_offset`` m (0: the path as it is); the directions are kept, and a pose
    without enough surface around its line stays (see the module docstring).
    """
    path = np.array(path, dtype=np.float64)
    if max_offset <= 0 or len(path) == 0:
        return path
    positions, directions = path[:, :3], path[:, 3:]
    norms = np.linalg.norm(directions, axis=1, keepdims=True)
    directions = directions / np.maximum(norms, 1e-12)  # (T, 3)
    reach = float(np.hypot(max_offset, surface.radius))
    owner, found = neighbour_pairs(surface.tree, positions, reach)  # (K,) pose, cloud row
    if not len(owner):
        return path
    offsets = surface.points[found] - positions[owner]  # (K, 3)
    along = np.einsum('ij,ij->i', offsets, directions[owner])  # (K,) t of each point
    lateral = np.linalg.norm(offsets - along[:, None] * directions[owner], axis=1)
    on_line = (lateral <= surface.radius) & (np.abs(along) <= max_offset)
    keep = np.flatnonzero(on_line)
    keep = keep[_first_layer(owner[keep], along[keep])]
    shift = _hits(owner[keep], along[keep], offsets[keep], directions, max_offset,
                  surface.radius)  # (T,)
    path[:, :3] = positions + shift[:, None] * directions
    return path
