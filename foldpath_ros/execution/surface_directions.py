"""
Spray directions from the scanned surface: each pose turned to its local plane's normal.

The network's spray directions are a function of a path's relative position ``s``, and a
corrugated wall's normal swings along a long raster faster than its path head's units do
(issue 12, twenty-ninth session: the procedural containers' corrugated strokes swing a median
284 radians per unit ``s``, the shipped containers model's fastest first-layer unit 142,
``scripts/corrugation_probe.py bandwidth``; a field of ``s`` with the head's activation and
width fitted to one 76 m stroke alone gets 56 % of its directions within 10 degrees, a field
of position 100 %, ``corrugation_probe.py fit``). The scan knows where the surface faces.
:func:`turn_to_surface` gives a pose the normal of the plane fitted to the (at most)
``NEIGHBOURS`` nearest cloud points within ``RADIUS`` of it, signed to the network's side,
where

* at least ``MIN_POINTS`` points lie within ``RADIUS`` (not past the part's edge);
* they are planar: the smallest eigenvalue of their covariance is at most ``PLANARITY``
  times the middle one (not an edge, a corner, or a bar narrower than the patch);
* the normal lies within ``max_angle`` degrees of the network's direction (a face met at a
  wider angle is another face, not the one the network sprays).

Elsewhere the network's direction stays. Off by default (``max_angle`` 0) because it costs
paint: on the procedural test split (the model card, twenty-ninth session; the shipped set's
predictions, ``foldpath score --surface-directions 30``) it raises the containers' AP_DTW
32.4 -> 38.8 and lowers the others' by 0.2-3.3, and it lowers coverage in every category
(by 2.5-6.3 points, containers by 11.7): a gun that follows a corrugation's normal at the
spray speed turns faster than the retimer's ``max_angular_velocity`` (the expert's own
corrugated strokes do on 30 % of their length), and next to an edge a plane tilted by 10-25
degrees can still pass the planarity test.
"""
from foldpath_ros.execution.surface_snap import snap_to_surface
import numpy as np

#: Most cloud points a pose's plane is fitted to. On a 20,000-point scan of a 0.6 m box the
#: 16th lies about 1.7 cm away, of a 1-1.5 m cuboid 1.7-3.5 cm; of a 1.5-3 m container 5.5-7.3
#: cm, past RADIUS, so there a median 6-12 points are fitted and 10-46 % of the corrugated
#: walls' poses have fewer than MIN_POINTS and keep the network's direction (the measured
#: numbers are with these constants; the patch does not follow the cloud's spacing).
NEIGHBOURS = 16
#: Farthest point of the fit (m): past it the cloud is not the surface under the pose.
RADIUS = 0.05
#: Fewest points within RADIUS for a plane.
MIN_POINTS = 6
#: Smallest over middle covariance eigenvalue of a plane's points, at most.
PLANARITY = 0.1


def _unit(vectors):
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)


def local_planes(points, tree, positions, neighbours=NEIGHBOURS, radius=RADIUS):
    """
    Return ``(normals (T, 3), eigenvalues (T, 3), counts (T,))`` of planes at ``positions``.

    Each plane is fitted (least squares) to the ``neighbours`` points of ``points`` ``(M, 3)``
    (indexed by the ``scipy.spatial.cKDTree`` ``tree``) nearest to a position and within
    ``radius``; ``eigenvalues`` are its points' covariance eigenvalues, ascending, and
    ``counts`` how many there are. A position with fewer than 3 points gets a zero normal.
    """
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    k = min(int(neighbours), len(points))
    distance, rows = tree.query(positions, k=k, distance_upper_bound=radius)
    distance, rows = distance.reshape(len(positions), k), rows.reshape(len(positions), k)
    found = np.isfinite(distance)  # (T, k); missing neighbours have row len(points)
    counts = found.sum(axis=1)
    near = points[np.where(found, rows, 0)] * found[..., None]  # (T, k, 3)
    mean = near.sum(axis=1) / np.maximum(counts, 1)[:, None]
    centred = (near - mean[:, None, :]) * found[..., None]
    covariance = np.einsum('tki,tkj->tij', centred, centred) / np.maximum(counts, 1)[:, None,
                                                                                     None]
    values, vectors = np.linalg.eigh(covariance)  # ascending
    normals = np.where((counts >= 3)[:, None], vectors[:, :, 0], 0.0)
    return normals, values, counts


def turn_to_surface(path, surface, max_angle, neighbours=NEIGHBOURS, radius=RADIUS,
                    planarity=PLANARITY):
    """
    Return ``path`` ``(T, 6)`` with spray directions turned to the surface (module docstring).

    ``surface`` is a :class:`~foldpath_ros.execution.surface_snap.ScannedSurface`;
    ``max_angle`` (degrees, below 90) the widest turn, 0 for the path as it is. Positions are
    kept; the turned directions are unit vectors.
    """
    if not 0.0 <= max_angle < 90.0:
        raise ValueError(f'max_angle must be in [0, 90) degrees, got {max_angle!r}')
    if int(neighbours) < MIN_POINTS:
        raise ValueError(f'neighbours must be at least {MIN_POINTS}, got {neighbours!r}')
    path = np.array(path, dtype=np.float64)
    if max_angle == 0 or len(path) == 0:
        return path
    directions = _unit(path[:, 3:])
    normals, values, counts = local_planes(surface.points, surface.tree, path[:, :3],
                                           neighbours, radius)
    along = np.einsum('ij,ij->i', normals, directions)
    normals *= np.where(along < 0, -1.0, 1.0)[:, None]  # to the network's side
    cosine = np.abs(along)
    spread = values[:, 1] > 1e-12  # not all on one line
    turn = ((counts >= MIN_POINTS) & spread & (values[:, 0] <= planarity * values[:, 1])
            & (cosine >= np.cos(np.radians(max_angle))))
    path[turn, 3:] = normals[turn]
    return path


def needs_surface(max_offset, max_angle):
    """Return whether :func:`onto_surface` changes anything (a snap or a turn is on)."""
    return max_offset > 0 or max_angle > 0


def onto_surface(path, surface, max_offset, max_angle):
    """
    Return ``path`` snapped onto ``surface``, then turned to it: as the planner and scoring do.

    :func:`~foldpath_ros.execution.surface_snap.snap_to_surface` by at most ``max_offset`` m
    (``surface_snap``), then :func:`turn_to_surface` within ``max_angle`` degrees
    (``surface_directions``); each 0 is off.
    """
    return turn_to_surface(snap_to_surface(path, surface, max_offset), surface, max_angle)
