"""
Paint coverage: an open spray-deposition model on the part's mesh, and the coverage metric.

The FoldPath paper scores paint coverage with a proprietary simulator; this is an open stand-in
that keeps the physics that matter for comparing planners: where the paint lands, how much
(slow passes paint thicker), and what a part shadows.

Spray model (constants in :class:`SprayModel`; every one with its source)
    The gun sits ``standoff`` = 0.12 m behind the deposition point, along the spray direction
    (PaintNet's poses are deposition points 12 cm from the nozzle, ``../shared/DESIGN.md``
    section 3). It emits a round cone. On a plane square to the axis at the standoff, the film
    rate follows the *beta distribution* deposition profile used in spray-painting path
    planning (Balkan and Arikan 1999, "Modeling of paint flow rate flux for elliptical paint
    sprays by using experimental paint thickness distributions"; Chen, Xi et al. 2008)::

        q(rho) = q_max * (1 - rho^2 / R^2) ** (beta - 1)        for rho < R, else 0

    with ``R = spray_width / 2``: ``spray_width`` = 0.15 m is the generator's spray width at
    the 12 cm stand-off (:data:`foldpath_ros.data.expert.SPRAY_WIDTH`), ``beta`` = 2 (a
    paraboloid flux, the common middle of the fitted range). ``q_max = beta * Q / (pi R^2)``
    makes the footprint integrate to the deposited film volume rate ``Q`` =
    ``deposition_rate`` = 9e-7 m^3/s, chosen so the generator's expert raster (0.10 m pass
    spacing at 0.3 m/s) lays a ~30 um film, a typical single-coat dry film; coverage % does
    not depend on ``Q`` (thickness is linear in it, thresholds are relative).

    Off that plane the cone is a point source with the angular intensity that reproduces
    ``q`` on it: a face whose centroid is at distance ``r`` from the nozzle, at angle
    ``alpha`` off the axis (``tan(alpha) = rho / d`` with ``d`` the axial distance), seen with
    incidence cosine ``cos(i)`` between the ray and the face normal, receives::

        rate = q_max * (1 - tan(alpha)^2 / tan(alpha_R)^2) ** (beta - 1) / cos(alpha)^3
               * standoff^2 / r^2 * cos(i)                                        (m/s)

    with ``tan(alpha_R) = R / standoff`` (the cone's half-angle, 32 deg by default): the
    footprint widens linearly with distance, the film falls with the inverse square of the
    distance and with the cosine of the incidence angle (the projected area of a tilted face),
    and faces turned away (``cos(i) <= 0``) get nothing. Paint travelling farther than
    ``max_range`` = 0.3 m (2.5 stand-offs, where the on-axis rate is 16 % of the nominal) is
    ignored.

Occlusion
    A face receives paint from a pose only if the ray from the nozzle to the face's centroid
    hits that face first (for a deposition cell, see below: its largest face). Ray casting is
    ``trimesh``'s: Embree through ``embreex`` when installed, trimesh's pure-Python
    intersector otherwise (same answers, slower).

Time integration
    Thickness per face is the integral of the rate over the trajectory's time: each trajectory
    sample carries its share of time (trapezoid weights over ``t``), so a slower gun paints
    thicker. Samples where the trajectory's ``spraying`` flag is False (the retimer's trigger:
    ramps, overtravel, slow turns) deposit nothing. Consecutive samples are merged into
    integration stations: the travelled distance (position change plus ``standoff`` x direction
    change in radians) is cut into bins ``step`` = 1 cm long, and each bin becomes one station
    at the time-weighted mean pose of its samples, holding their total time. Stations are thus
    about 1 cm apart (never more than 2 cm), under a seventh of the footprint radius; the
    closed-form test of a single pass agrees to 2 % of its peak film.

Mesh resolution
    The generator's meshes are coarse (a cuboid has 12 triangles); the simulation splits
    triangles at the midpoint of their longest edge (:func:`bisect_to_size`) until no edge is
    longer than ``max_face_edge`` = 0.05 m, a third of the spray width, and reports thickness
    per subdivided face. Long thin input triangles (the corrugations' strips) stay narrow, so
    faces whose centroids fall in the same ``max_face_edge / 2`` voxel with the same rounded
    normal (``round(2 n)``, about 30 degree bins) form one *deposition cell*, simulated once at
    its largest face with its area-weighted normal; each face gets its cell's film.

Coverage (the issue's definition, after MaskPlanner's coverage script)
    The reference is the expert paths' own simulation. Its painted area is the set of faces
    whose thickness reaches the 10th percentile (area-weighted) of the reference's non-zero
    thicknesses; coverage % is the share of that area (by face area) where the prediction's
    film also reaches that threshold. Thickness uniformity is the area-weighted coefficient of
    variation (std / mean) of the prediction's film over the faces it covers.
"""
from dataclasses import dataclass
import itertools

import numpy as np

STANDOFF = 0.12
"""Nozzle to deposition point, metres (PaintNet)."""
SPRAY_WIDTH = 0.15
"""Footprint diameter at the stand-off, metres (the data generator's spray width)."""


@dataclass(frozen=True)
class SprayModel:
    """
    Constants of the spray-deposition model (SI units); see the module docstring for sources.

    Validated on construction: every field must be a finite positive number.
    """

    # Nozzle to deposition point along the spray direction (m).
    standoff: float = STANDOFF
    # Diameter (m) of the footprint on a square plane at the stand-off.
    spray_width: float = SPRAY_WIDTH
    # Beta-distribution exponent of the radial flux profile (1: flat disc; larger: peakier).
    beta: float = 2.0
    # Deposited film volume per second (m^3/s).
    deposition_rate: float = 9e-7
    # Farthest distance (m) from the nozzle at which paint is still counted.
    max_range: float = 0.3
    # Largest spacing (m) between integration stations along a trajectory.
    step: float = 0.01
    # Longest mesh edge (m) after subdivision for the simulation.
    max_face_edge: float = 0.05

    def __post_init__(self):
        """Reject non-finite, zero or negative constants, naming the field."""
        for name in ('standoff', 'spray_width', 'beta', 'deposition_rate', 'max_range',
                     'step', 'max_face_edge'):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or \
                    not np.isfinite(value) or value <= 0:
                raise ValueError(f'SprayModel.{name} must be a finite positive number, '
                                 f'got {value!r}')
        if self.max_range <= self.standoff:
            raise ValueError(f'SprayModel.max_range ({self.max_range}) must exceed the '
                             f'standoff ({self.standoff})')

    @property
    def footprint_radius(self):
        """Return ``R`` (m), the footprint radius at the stand-off."""
        return self.spray_width / 2.0

    @property
    def peak_rate(self):
        """Return ``q_max`` (m/s), the film rate on the axis at the stand-off."""
        return self.beta * self.deposition_rate / (np.pi * self.footprint_radius ** 2)

    def plane_profile(self, rho):
        """Return the film rate (m/s) at radius ``rho`` (m) on a square plane at the stand-off."""
        rho = np.asarray(rho, dtype=np.float64)
        inside = np.clip(1.0 - (rho / self.footprint_radius) ** 2, 0.0, None)
        return self.peak_rate * inside ** (self.beta - 1.0)


def bisect_to_size(vertices, faces, max_edge, max_rounds=64):
    """
    Split triangles at the midpoint of their longest edge until no edge exceeds ``max_edge``.

    Longest-edge bisection keeps long thin triangles (corrugation strips, window frames) from
    being over-refined across their short side, as 4-way subdivision would. The result may
    have T-junctions (a vertex on a neighbour's edge): the surface is the same, which is all
    the deposition model and the ray casting need.

    Parameters
    ----------
    vertices
        (V, 3) metres.
    faces
        (F, 3) vertex indices, counter-clockwise seen from outside.
    max_edge
        longest allowed edge (m).
    max_rounds
        safety bound on the bisection rounds.

    Returns
    -------
    ``(vertices (V', 3), faces (F', 3))`` with the input orientation.

    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if not max_edge > 0:
        raise ValueError(f'max_edge must be positive, got {max_edge}')
    for _ in range(max_rounds):
        corners = vertices[faces]  # (F, 3, 3)
        edges = np.linalg.norm(corners[:, [1, 2, 0]] - corners, axis=2)  # (F, 3): ab, bc, ca
        longest = edges.argmax(axis=1)  # (F,)
        split = edges[np.arange(len(faces)), longest] > max_edge
        if not np.any(split):
            return vertices, faces
        chosen = faces[split]  # (S, 3)
        roll = longest[split]
        # rotate each face so its longest edge is (a, b): orientation is preserved
        order = (roll[:, None] + np.arange(3)[None, :]) % 3  # (S, 3)
        a, b, c = np.take_along_axis(chosen, order, axis=1).T
        midpoints = (vertices[a] + vertices[b]) / 2  # (S, 3)
        m = len(vertices) + np.arange(len(chosen))
        vertices = np.vstack([vertices, midpoints])
        faces = np.vstack([faces[~split], np.column_stack([a, m, c]),
                           np.column_stack([m, b, c])])
    raise ValueError(f'bisection did not reach {max_edge} m edges in {max_rounds} rounds')


class PaintMesh:
    """
    A part's mesh prepared for the simulation: subdivided, with centroids, normals, areas.

    Attributes: ``mesh`` (the subdivided ``trimesh.Trimesh``, metres), ``centroids`` (F, 3),
    ``normals`` (F, 3) unit outward normals, ``areas`` (F,) m^2.
    """

    def __init__(self, mesh, max_face_edge=SprayModel.max_face_edge):
        """Subdivide ``mesh`` (a trimesh.Trimesh in metres) to ``max_face_edge`` metres."""
        from scipy.spatial import cKDTree
        import trimesh
        if not isinstance(mesh, trimesh.Trimesh):
            raise ValueError(f'expected a trimesh.Trimesh, got {type(mesh).__name__}')
        if len(mesh.faces) == 0:
            raise ValueError('the mesh has no faces')
        vertices, faces = bisect_to_size(mesh.vertices, mesh.faces, max_face_edge)
        self.mesh = trimesh.Trimesh(vertices, faces, process=False)
        keep = self.mesh.area_faces > 0
        if not np.all(keep):
            self.mesh.update_faces(keep)
            self.mesh.remove_unreferenced_vertices()
        self.centroids = np.asarray(self.mesh.triangles_center)  # (F, 3)
        self.normals = np.asarray(self.mesh.face_normals)  # (F, 3)
        self.areas = np.asarray(self.mesh.area_faces)  # (F,)
        # deposition cells: faces whose centroids share a (max_face_edge / 2) voxel and whose
        # normals round to the same (2 n) integer vector are simulated once, at the largest
        # face of the cell, with the cell's area-weighted normal
        self.cell_size = max_face_edge / 2
        keys = np.column_stack([np.floor(self.centroids / self.cell_size),
                                np.round(self.normals * 2.0)]).astype(np.int64)  # (F, 6)
        _, self.face_cell = np.unique(keys, axis=0, return_inverse=True)  # (F,)
        self.face_cell = self.face_cell.reshape(-1)
        order = np.lexsort((-self.areas, self.face_cell))
        first = np.flatnonzero(np.r_[True, np.diff(self.face_cell[order]) != 0])
        self.cell_face = order[first]  # (C,) the representative face of each cell
        cells = len(self.cell_face)
        normal_sum = np.stack([np.bincount(self.face_cell, self.areas * self.normals[:, d],
                                           minlength=cells) for d in range(3)], axis=1)
        norm = np.linalg.norm(normal_sum, axis=1, keepdims=True)
        self.cell_normals = np.where(norm > 0, normal_sum / np.maximum(norm, 1e-300),
                                     self.normals[self.cell_face])  # (C, 3)
        self.cell_centroids = self.centroids[self.cell_face]  # (C, 3)
        self.tree = cKDTree(self.cell_centroids)
        self.ray = self.mesh.ray

    def __len__(self):
        """Return the number of (subdivided) faces."""
        return len(self.areas)


def _trajectory_arrays(trajectory):
    """Return ``(t, positions, directions, spraying)`` of a Trajectory or a tuple."""
    if isinstance(trajectory, tuple):
        if len(trajectory) not in (3, 4):
            raise ValueError('a trajectory tuple is (t, positions, directions[, spraying])')
        t, positions, directions = trajectory[:3]
        spraying = trajectory[3] if len(trajectory) == 4 else None
    else:
        t, positions, directions = trajectory.t, trajectory.positions, trajectory.directions
        spraying = getattr(trajectory, 'spraying', None)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    positions = np.asarray(positions, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    if positions.shape != (len(t), 3) or directions.shape != (len(t), 3):
        raise ValueError(f'trajectory arrays disagree: t {t.shape}, positions '
                         f'{positions.shape}, directions {directions.shape}')
    if len(t) < 2:
        raise ValueError('a trajectory needs at least 2 samples')
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(positions))
            and np.all(np.isfinite(directions))):
        raise ValueError('trajectory contains non-finite values')
    if np.any(np.diff(t) < 0):
        raise ValueError('trajectory times must be non-decreasing')
    norms = np.linalg.norm(directions, axis=1)
    if np.any(norms < 1e-9):
        raise ValueError('trajectory has a zero-length spray direction')
    spraying = (np.ones(len(t), dtype=bool) if spraying is None
                else np.asarray(spraying, dtype=bool).reshape(-1))
    if spraying.shape != t.shape:
        raise ValueError(f'spraying has shape {spraying.shape}, expected {t.shape}')
    return t, positions, directions / norms[:, None], spraying


def deposition_stations(trajectory, model=SprayModel()):
    """
    Merge a trajectory's samples into integration stations, one per ``model.step`` travelled.

    Parameters
    ----------
    trajectory
        a :class:`foldpath_ros.execution.Trajectory` or a tuple ``(t (K,), positions (K, 3) m,
        directions (K, 3), spraying (K,) bool optional)``.
    model
        the :class:`SprayModel` (for ``step`` and ``standoff``).

    Returns
    -------
    ``(positions (S, 3), directions (S, 3), seconds (S,))``: the time-weighted mean
    deposition point and unit spray direction of each station and the spraying time it
    stands for; ``seconds.sum()`` is the trajectory's total spraying time.

    """
    t, positions, directions, spraying = _trajectory_arrays(trajectory)
    weights = np.zeros(len(t))  # (K,) trapezoid shares of time
    gaps = np.diff(t)
    weights[:-1] += gaps / 2
    weights[1:] += gaps / 2
    weights *= spraying
    travel = (np.linalg.norm(np.diff(positions, axis=0), axis=1)
              + model.standoff * np.arccos(np.clip(
                  np.einsum('kd,kd->k', directions[1:], directions[:-1]), -1.0, 1.0)))
    station = np.floor(np.r_[0.0, np.cumsum(travel)] / model.step).astype(np.int64)  # (K,)
    station = np.r_[0, np.cumsum(np.diff(station) != 0)]  # consecutive ids, (K,)
    count = station[-1] + 1
    seconds = np.bincount(station, weights=weights, minlength=count)  # (S,)
    mean_position = np.stack([np.bincount(station, weights=weights * positions[:, d],
                                          minlength=count) for d in range(3)], axis=1)
    mean_direction = np.stack([np.bincount(station, weights=weights * directions[:, d],
                                           minlength=count) for d in range(3)], axis=1)
    keep = seconds > 0
    mean_position = mean_position[keep] / seconds[keep, None]
    norm = np.linalg.norm(mean_direction[keep], axis=1)
    if np.any(norm < 1e-9):
        raise ValueError('spray direction reverses within one integration step')
    return mean_position, mean_direction[keep] / norm[:, None], seconds[keep]


def _station_rates(paint_mesh, nozzles, axes, model):
    """
    Return the unoccluded film rates of a batch of nozzle poses.

    ``nozzles`` (S, 3) m and unit ``axes`` (S, 3); returns ``(station, cell, rate, ray)``:
    one entry per (station, deposition cell) pair inside the cone and facing the nozzle,
    ``rate`` in m/s, ``ray`` the unit vector from the nozzle to the cell's representative
    face centroid.
    """
    tan_cone = model.footprint_radius / model.standoff
    cos_cone = 1.0 / np.sqrt(1.0 + tan_cone ** 2)
    # smallest ball around the cone truncated at max_range: centre halfway along the axis
    radius = model.max_range * np.sqrt(max(0.25, 1.25 - cos_cone))
    candidates = paint_mesh.tree.query_ball_point(nozzles + model.max_range / 2 * axes, radius)
    counts = np.fromiter((len(c) for c in candidates), dtype=np.intp, count=len(candidates))
    station = np.repeat(np.arange(len(nozzles)), counts)  # (P,)
    if station.size == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty, np.zeros(0), np.zeros((0, 3))
    cell = np.fromiter(itertools.chain.from_iterable(candidates), dtype=np.intp,
                       count=station.size)
    offset = paint_mesh.cell_centroids[cell] - nozzles[station]  # (P, 3)
    distance = np.linalg.norm(offset, axis=1)
    axial = np.einsum('cd,cd->c', offset, axes[station])
    keep = (axial > 1e-9) & (distance <= model.max_range)
    station, cell, offset, distance, axial = (
        station[keep], cell[keep], offset[keep], distance[keep], axial[keep])
    tan_sq = np.maximum(distance ** 2 - axial ** 2, 0.0) / axial ** 2
    inside = 1.0 - tan_sq / tan_cone ** 2
    ray = offset / distance[:, None]
    incidence = -np.einsum('cd,cd->c', paint_mesh.cell_normals[cell], ray)
    keep = (inside > 0) & (incidence > 0)
    station, cell, ray, distance, axial = (
        station[keep], cell[keep], ray[keep], distance[keep], axial[keep])
    cos_alpha = axial / distance
    rate = (model.peak_rate * inside[keep] ** (model.beta - 1.0) / cos_alpha ** 3
            * (model.standoff / distance) ** 2 * incidence[keep])
    return station, cell, rate, ray


def simulate_thickness(paint_mesh, trajectories, model=SprayModel(), occlusion=True):
    """
    Simulate the film (m) each face of ``paint_mesh`` receives from a set of trajectories.

    Parameters
    ----------
    paint_mesh
        a :class:`PaintMesh`.
    trajectories
        iterable of trajectories as :func:`deposition_stations` takes them (metres).
    model
        the :class:`SprayModel`.
    occlusion
        cast rays so shadowed faces get no paint (``False`` only for tests and studies).

    Returns
    -------
    (F,) float64 film thickness per face, metres.

    """
    film = np.zeros(len(paint_mesh.cell_face))  # per deposition cell
    stations = [deposition_stations(trajectory, model) for trajectory in trajectories]
    if not stations:
        return np.zeros(len(paint_mesh))
    positions = np.concatenate([s[0] for s in stations])  # (S, 3)
    directions = np.concatenate([s[1] for s in stations])  # (S, 3)
    seconds = np.concatenate([s[2] for s in stations])  # (S,)
    nozzles = positions - model.standoff * directions  # (S, 3)
    batch = 2000
    for start in range(0, len(nozzles), batch):
        part = slice(start, start + batch)
        station, cell, rate, ray = _station_rates(paint_mesh, nozzles[part], directions[part],
                                                  model)
        if occlusion and cell.size:
            first = paint_mesh.ray.intersects_first(nozzles[part][station], ray)
            visible = first == paint_mesh.cell_face[cell]
            station, cell, rate = station[visible], cell[visible], rate[visible]
        film += np.bincount(cell, weights=rate * seconds[part][station], minlength=len(film))
    return film[paint_mesh.face_cell]  # (F,)


def _weighted_percentile(values, weights, percentile):
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    position = np.searchsorted(cumulative, percentile / 100.0 * cumulative[-1], side='left')
    return float(values[order][min(position, len(values) - 1)])


@dataclass(frozen=True)
class CoverageResult:
    """
    Coverage of a predicted film against the reference film on the same faces.

    ``coverage_percent`` (0-100), ``threshold`` (m, the reference's 10th-percentile film),
    ``uniformity_cv`` (std / mean of the prediction's film over the faces it covers; NaN when
    it covers none), ``reference_area`` and ``covered_area`` (m^2).
    """

    coverage_percent: float
    threshold: float
    uniformity_cv: float
    reference_area: float
    covered_area: float


def coverage(reference_thickness, predicted_thickness, face_areas, percentile=10.0):
    """
    Compare a predicted film with the reference (expert) film, per the module docstring.

    Parameters
    ----------
    reference_thickness
        (F,) film per face of the reference paths (m).
    predicted_thickness
        (F,) film per face of the predicted paths (m).
    face_areas
        (F,) face areas (m^2).
    percentile
        the reference's area-weighted percentile of non-zero film that defines painted.

    Returns
    -------
    a :class:`CoverageResult`.

    """
    reference = np.asarray(reference_thickness, dtype=np.float64).reshape(-1)
    predicted = np.asarray(predicted_thickness, dtype=np.float64).reshape(-1)
    areas = np.asarray(face_areas, dtype=np.float64).reshape(-1)
    if not (reference.shape == predicted.shape == areas.shape):
        raise ValueError(f'thickness/area arrays differ in length: {reference.shape}, '
                         f'{predicted.shape}, {areas.shape}')
    if not 0 <= percentile < 100:
        raise ValueError(f'percentile must be in [0, 100), got {percentile}')
    painted = reference > 0
    if not np.any(painted):
        raise ValueError('the reference paints no face; coverage is undefined')
    threshold = _weighted_percentile(reference[painted], areas[painted], percentile)
    reference_area_mask = reference >= threshold
    covered = reference_area_mask & (predicted >= threshold)
    reference_area = float(areas[reference_area_mask].sum())
    covered_area = float(areas[covered].sum())
    if covered_area > 0:
        film = predicted[covered]
        weight = areas[covered]
        mean = np.average(film, weights=weight)
        cv = float(np.sqrt(np.average((film - mean) ** 2, weights=weight)) / mean)
    else:
        cv = float('nan')
    return CoverageResult(coverage_percent=100.0 * covered_area / reference_area,
                          threshold=threshold, uniformity_cv=cv,
                          reference_area=reference_area, covered_area=covered_area)
