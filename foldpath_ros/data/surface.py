"""Uniform point sampling on a triangle mesh surface, seeded and vectorised."""
import numpy as np


def sample_surface(vertices, faces, count, rng):
    """
    Return ``count`` points (count, 3) drawn uniformly by area on a triangle mesh.

    ``vertices`` (V, 3) and ``faces`` (F, 3) define the mesh (any unit; points come out in
    the same unit); ``rng`` is a ``numpy.random.Generator``, so the sample is reproducible.
    Triangles are picked with probability proportional to area, then a point is drawn
    uniformly inside each with folded barycentric coordinates.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    triangles = vertices[faces]  # (F, 3, 3)
    edge_a = triangles[:, 1] - triangles[:, 0]  # (F, 3)
    edge_b = triangles[:, 2] - triangles[:, 0]  # (F, 3)
    area = 0.5 * np.linalg.norm(np.cross(edge_a, edge_b), axis=1)  # (F,)
    total = area.sum()
    if not np.isfinite(total) or total <= 0.0:
        raise ValueError('cannot sample a mesh of zero or non-finite surface area')
    cumulative = np.cumsum(area)
    picks = np.searchsorted(cumulative, rng.random(count) * cumulative[-1], side='right')
    picks = np.minimum(picks, len(faces) - 1)  # (count,)
    r = rng.random((count, 2))
    fold = r.sum(axis=1) > 1.0
    r[fold] = 1.0 - r[fold]
    return (triangles[picks, 0] + r[:, :1] * edge_a[picks]
            + r[:, 1:] * edge_b[picks])  # (count, 3)
