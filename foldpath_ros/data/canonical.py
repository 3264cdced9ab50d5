"""
Canonical yaw: turn a centred part about the vertical axis into a pose computed from its cloud.

Training, ``foldpath eval``, ``foldpath plan`` and the node all call :func:`canonical_rotation`
on the normalised cloud (after centring and scaling, z up) and run the network in the rotated
frame; :func:`from_canonical` turns the network's poses back. The network then never has to
learn the yaw symmetry (full-yaw augmentation slowed early learning sharply, issue 12).

The rule, on the horizontal footprint (x, y) of the cloud:

1. The edge directions of the footprint's minimum-area bounding rectangle (rotating calipers
   over the convex hull; principal axes when the footprint is a line) fix the yaw modulo 90°.
   A hull edge is a property of the part's outline, not of the sample density, so a noisy or
   partial scan of the same part gives the same axes.
2. Of the four rotations that align those edges with x and y, keep the ones that put the
   longer side along x. When the sides are within ``tie_tolerance`` of each other (a square
   footprint) both axes remain.
3. Sign: the offset of the cloud's mean from the rectangle's middle, as a fraction of the
   rectangle's side, along x: when some candidate's exceeds ``offset_threshold`` in
   magnitude, keep those where it is positive; else the same along y. A part with a clear
   one-sided mass (a shelf's back panel: 0.07-0.20 of its depth on the procedural shelves,
   against at most 0.03 of sampling noise on the symmetric categories) so faces the same way
   whatever its yaw.
4. Of what remains, the smallest rotation. The ambiguities left at this step are symmetries of
   the footprint (a box turned by 180° is the same box), so any choice gives a valid plan; the
   smallest one is stable and leaves an already canonical part untouched, which is how the
   procedural generator builds its parts (longer side along x).

Rotations are about the origin of the normalised frame (the part's centre), so centring and
scaling commute with them.
"""
import math

import numpy as np

TIE_TOLERANCE = 0.05
OFFSET_THRESHOLD = 0.04


def rotation_z(angle):
    """Return the ``(3, 3)`` rotation about +z by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap(angle):
    """Return ``angle`` wrapped to ``(-π, π]``."""
    return math.pi - (math.pi - angle) % (2.0 * math.pi)


def _hull(xy):
    """Return the convex hull vertices (H, 2) of ``xy``, or None when it is degenerate."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(xy)
    except (QhullError, ValueError):
        return None
    return xy[hull.vertices]


def footprint_axes_angle(xy, hull=None):
    """
    Return the angle in ``[0, π/2)`` of the footprint's minimum-area rectangle's edges.

    ``xy`` ``(M, 2)``; ``hull``: its convex hull vertices when the caller has them (None: a
    degenerate footprint). Falls back to the principal axis when the hull is degenerate (all
    points on a line) and to 0 when the points have no horizontal spread at all.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if hull is None:
        centred = xy - xy.mean(axis=0)
        covariance = centred.T @ centred
        if not np.trace(covariance) > 0.0:
            return 0.0
        values, vectors = np.linalg.eigh(covariance)
        major = vectors[:, -1]
        return math.atan2(major[1], major[0]) % (math.pi / 2.0)
    edges = np.roll(hull, -1, axis=0) - hull  # (H, 2)
    angles = np.unique(np.round(np.arctan2(edges[:, 1], edges[:, 0]) % (math.pi / 2.0), 12))
    c, s = np.cos(angles), np.sin(angles)  # (A,)
    # hull points in each candidate frame: u = R(-a) p
    u = hull[None, :, 0] * c[:, None] + hull[None, :, 1] * s[:, None]  # (A, H)
    v = -hull[None, :, 0] * s[:, None] + hull[None, :, 1] * c[:, None]
    area = (u.max(axis=1) - u.min(axis=1)) * (v.max(axis=1) - v.min(axis=1))  # (A,)
    return float(angles[int(np.argmin(area))] % (math.pi / 2.0))


def canonical_yaw(points, tie_tolerance=TIE_TOLERANCE, offset_threshold=OFFSET_THRESHOLD):
    """
    Return the yaw (radians, ``(-π, π]``) that turns ``points`` into the canonical pose.

    ``points`` ``(M, 3)`` (z up, centred; only x and y are read). The canonical cloud is
    ``points @ rotation_z(yaw).T``. See the module docstring for the rule.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f'canonical_yaw: points must have shape (M, 3), M >= 1, '
                         f'got {points.shape}')
    if not np.isfinite(points).all():
        raise ValueError('canonical_yaw: points must be finite')
    xy = points[:, :2]
    hull = _hull(xy) if len(xy) >= 3 else None
    base = footprint_axes_angle(xy, hull)
    outline = xy if hull is None else hull
    candidates = []
    for k in range(4):
        yaw = _wrap(-(base + k * math.pi / 2.0))  # rotates the edge at `base + k·90°` onto +x
        c, s = math.cos(yaw), math.sin(yaw)
        rotated = outline @ np.array([[c, s], [-s, c]])  # (H, 2) = R(yaw) p
        low, high = rotated.min(axis=0), rotated.max(axis=0)
        extent = high - low  # (2,)
        mean = xy.mean(axis=0) @ np.array([[c, s], [-s, c]])  # (2,)
        offset = (mean - 0.5 * (low + high)) / np.maximum(extent, 1e-12)
        candidates.append({'yaw': yaw, 'extent': extent, 'offset': offset})
    longest = max(max(c['extent']) for c in candidates)
    tie = longest > 0 and abs(candidates[0]['extent'][0] - candidates[0]['extent'][1]) \
        <= tie_tolerance * longest
    if not tie:
        candidates = [c for c in candidates if c['extent'][0] >= c['extent'][1]]
    for axis in (0, 1):
        if any(abs(c['offset'][axis]) > offset_threshold for c in candidates):
            candidates = [c for c in candidates if c['offset'][axis] > offset_threshold] \
                or candidates
            break
    best = min(candidates, key=lambda c: (round(abs(c['yaw']), 9), c['yaw']))
    return float(best['yaw'])


def canonical_rotation(points, **options):
    """Return the ``(3, 3)`` rotation ``R`` with ``points @ R.T`` in the canonical pose."""
    return rotation_z(canonical_yaw(points, **options))


def rotate_poses(values, rotation):
    """
    Return points ``(..., 3)`` or poses ``(..., 6)`` mapped by ``rotation`` ``(3, 3)``.

    Positions and (for poses) directions are both rotated; numpy in, numpy out, same float
    dtype as the input (float64 for integer input).
    """
    values = np.asarray(values)
    if values.shape[-1] not in (3, 6):
        raise ValueError(f'expected (..., 3) points or (..., 6) poses, got {values.shape}')
    dtype = values.dtype if np.issubdtype(values.dtype, np.floating) else np.float64
    rotation = np.asarray(rotation, dtype=np.float64)
    out = np.empty(values.shape, dtype=dtype)
    out[..., :3] = values[..., :3] @ rotation.T
    if values.shape[-1] == 6:
        out[..., 3:] = values[..., 3:] @ rotation.T
    return out


def to_canonical(item):
    """
    Return a copy of a data-set item turned into its canonical pose (see :func:`make_item`).

    ``'points'`` and every path are rotated; the rotation is stored as ``'rotation'``
    (``(3, 3)``, canonical = original @ R.T) for :func:`from_canonical`.
    """
    rotation = canonical_rotation(item['points'])
    out = dict(item)
    out['points'] = rotate_poses(item['points'], rotation)
    out['paths'] = [rotate_poses(path, rotation) for path in item['paths']]
    out['rotation'] = rotation
    return out


def from_canonical(values, rotation):
    """Return canonical-frame points/poses ``values`` turned back by ``rotation``'s inverse."""
    return rotate_poses(values, np.asarray(rotation, dtype=np.float64).T)
