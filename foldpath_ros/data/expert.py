"""
Expert-style spray paths: one boustrophedon raster per painted panel of a part.

What a paint-shop programmer writes for a flat (or corrugated) rectangular face:

- Spray width ``SPRAY_WIDTH`` = 0.15 m at the 12 cm deposition stand-off; passes overlap by
  a third, so the pass spacing is at most ``PASS_SPACING`` = 0.10 m. A face ``length_v`` wide
  gets ``n = ceil(length_v / PASS_SPACING)`` passes at the centres of ``n`` equal bands
  (spacing ``length_v / n``), so the outer half-spray covers the edges.
- Passes run along the panel's ``u`` axis (the builders in :mod:`.parts` choose the longer
  side, or the direction the corrugation asks for), alternating direction, joined by
  semicircular U-turns of radius ``spacing / 2`` in the panel plane.
- Where the edge is free space the gun runs ``OVERSHOOT`` = 0.05 m past it before turning
  (the U-turn lies further out); where a wall is in the way (inside a shelf compartment) the
  pass stops ``WALL_CLEARANCE`` + the turn radius short of the wall, so the U-turn stays on
  the face.
- Points every ``POINT_STEP`` (<= 1 cm) of arc length; a pose is the deposition point and the
  spray direction along the inward surface normal (``-normal``; on corrugated faces the local
  normal of the wave).

Which points lie on the part: exactly those whose panel coordinates fall inside the panel
rectangle (``ExpertPath.on_part``); they lie on the mesh surface (to float precision). The
others (overshoot and the U-turns beyond a free edge) lie in the panel's plane extended past
its edge, by definition off the part.
"""
from dataclasses import dataclass

import numpy as np

SPRAY_WIDTH = 0.15
PASS_SPACING = 0.10
OVERSHOOT = 0.05
WALL_CLEARANCE = 0.02
POINT_STEP = 0.01
MAX_PATHS = 30


@dataclass(frozen=True)
class ExpertPath:
    """
    One expert stroke: ``poses`` (K, 6) metres + unit spray direction, and its metadata.

    ``on_part`` (K,) is True where the deposition point lies on the painted face (inside the
    panel rectangle); ``passes`` is the number of raster passes.
    """

    panel: str
    poses: np.ndarray
    on_part: np.ndarray
    passes: int


def _segment(start, end, step):
    """Return points (M, 2) from ``start`` to ``end`` in panel coordinates, ``end`` excluded."""
    count = max(1, int(np.ceil(np.hypot(*(np.subtract(end, start))) / step)))
    t = np.arange(count) / count  # (M,)
    return np.asarray(start) + t[:, None] * (np.subtract(end, start))[None, :]


def _arc(centre, radius, side, step):
    """
    Return a U-turn semicircle (M, 2) from ``centre - (0, r)`` to ``centre + (0, r)``.

    ``side`` = +1 bulges towards +a, -1 towards -a; the end point is excluded.
    """
    count = max(2, int(np.ceil(np.pi * radius / step)))
    theta = np.arange(count) * (np.pi / count)  # (M,)
    return np.stack([centre[0] + side * radius * np.sin(theta),
                     centre[1] - radius * np.cos(theta)], axis=1)


def raster_coordinates(panel, pass_spacing=PASS_SPACING, overshoot=OVERSHOOT,
                       wall_clearance=WALL_CLEARANCE, step=POINT_STEP):
    """
    Return the raster of ``panel`` in panel coordinates: (M, 2) ``(a, b)`` metres, passes.

    ``a`` runs along ``u_axis`` in ``[0, length_u]`` on the face, ``b`` along ``v_axis``.
    """
    passes = max(1, int(np.ceil(panel.length_v / pass_spacing - 1e-9)))
    spacing = panel.length_v / passes
    radius = spacing / 2.0
    turn_inset = wall_clearance + (radius if passes > 1 else 0.0)
    a_start = -overshoot if panel.overshoot[0] else turn_inset
    a_end = panel.length_u + overshoot if panel.overshoot[1] else panel.length_u - turn_inset
    if a_end - a_start < step:  # a face too short to turn inside: one point per pass
        a_start = a_end = (a_start + a_end) / 2.0
    bands = (np.arange(passes) + 0.5) * spacing  # (passes,)
    pieces = []
    for i, b in enumerate(bands):
        forward = i % 2 == 0
        first, last = (a_start, a_end) if forward else (a_end, a_start)
        if first != last:
            pieces.append(_segment((first, b), (last, b), step))
        if i + 1 < passes:
            pieces.append(_arc((last, b + radius), radius, 1.0 if forward else -1.0, step))
    end_a = a_end if (passes - 1) % 2 == 0 else a_start
    pieces.append(np.array([[end_a, bands[-1]]]))
    return np.concatenate(pieces), passes


def panel_poses(panel, coordinates):
    """Map panel coordinates (M, 2) to poses (M, 6): surface point + inward spray direction."""
    a, b = coordinates[:, 0], coordinates[:, 1]
    points = (panel.origin[None, :] + a[:, None] * panel.u_axis[None, :]
              + b[:, None] * panel.v_axis[None, :])  # (M, 3)
    normals = np.broadcast_to(panel.normal, points.shape).copy()  # (M, 3)
    corr = panel.corrugation
    if corr is not None:
        c = a if corr.axis == 0 else b
        axis = panel.u_axis if corr.axis == 0 else panel.v_axis
        length = panel.length_u if corr.axis == 0 else panel.length_v
        points += corr.mesh_offset(c)[:, None] * panel.normal[None, :]
        slope = np.where((c >= 0.0) & (c <= length), corr.slope(c), 0.0)
        normals = panel.normal[None, :] - slope[:, None] * axis[None, :]
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return np.concatenate([points, -normals], axis=1)


def plan_panel(panel, **raster_options):
    """Return the :class:`ExpertPath` rastering one panel (see the module docstring)."""
    coordinates, passes = raster_coordinates(panel, **raster_options)
    tol = 1e-9
    on_part = ((coordinates[:, 0] >= -tol) & (coordinates[:, 0] <= panel.length_u + tol)
               & (coordinates[:, 1] >= -tol) & (coordinates[:, 1] <= panel.length_v + tol))
    return ExpertPath(panel=panel.name, poses=panel_poses(panel, coordinates),
                      on_part=on_part, passes=passes)


def expert_strokes(part, **raster_options):
    """Return the :class:`ExpertPath` of every painted panel of ``part``, in painting order."""
    strokes = [plan_panel(panel, **raster_options) for panel in part.panels]
    if len(strokes) > MAX_PATHS:
        raise ValueError(f'{part.name}: {len(strokes)} expert paths exceed {MAX_PATHS}')
    return strokes


def expert_paths(part, **raster_options):
    """
    Return the expert paths of ``part``: list of (K_i, 6) float64, metres + unit direction.

    Deterministic: a function of the part's geometry only.
    """
    return [stroke.poses for stroke in expert_strokes(part, **raster_options)]
