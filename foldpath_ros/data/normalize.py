"""
Normalisation between metres and the network's space (PaintNet's convention).

``normalised = (position - centre) / scale``; directions are unit vectors and pass through
unchanged. For a training sample the centre is the mean of its mesh vertices and the scale is
the per-dataset factor: the mean over the training meshes of the largest distance of a vertex
from that mesh's vertex mean (metres).
"""
from dataclasses import dataclass

import numpy as np


def mesh_centre(vertices):
    """Return the mean (3,) of mesh vertices (V, 3), float64."""
    return np.asarray(vertices, dtype=np.float64).mean(axis=0)


def surface_centroid(vertices, faces):
    """
    Return the area-weighted centroid (3,) of a triangle mesh's surface, float64.

    The expected centroid of a uniform surface sample: where a scanned cloud's own mean lies.
    """
    triangles = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0],
                                         triangles[:, 2] - triangles[:, 0]), axis=1)  # (F,)
    if not area.sum() > 0:
        raise ValueError('cannot take the surface centroid of a mesh without area')
    return (area[:, None] * triangles.mean(axis=1)).sum(axis=0) / area.sum()


CENTRES = ('vertices', 'surface')


def centre_of(vertices, faces, centre='vertices'):
    """
    Return a sample's normalisation centre (3,): the vertex mean or the surface centroid.

    ``'vertices'`` is PaintNet's convention (the data contract's default); ``'surface'`` is
    what a uniform cloud's own mean estimates, i.e. what a planner centring a scanned cloud on
    its mean sees. The two differ on meshes whose vertices are not spread evenly by area.
    """
    if centre == 'vertices':
        return mesh_centre(vertices)
    if centre == 'surface':
        return surface_centroid(vertices, faces)
    raise ValueError(f'centre must be one of {CENTRES}, got {centre!r}')


def max_vertex_distance(vertices):
    """Return the largest distance of a vertex (V, 3) from the vertices' mean, same unit."""
    vertices = np.asarray(vertices, dtype=np.float64)
    return float(np.linalg.norm(vertices - vertices.mean(axis=0), axis=1).max())


def scale_factor(vertex_sets):
    """
    Return the dataset factor: mean over meshes of :func:`max_vertex_distance`.

    ``vertex_sets`` is an iterable of (V_i, 3) vertex arrays (metres for metres out).
    """
    distances = [max_vertex_distance(v) for v in vertex_sets]
    if not distances:
        raise ValueError('cannot compute a scale factor from zero meshes')
    return float(np.mean(distances))


@dataclass(frozen=True)
class Normalization:
    """Centre (3,) and scale (metres) mapping metres to normalised network space."""

    centre: np.ndarray
    scale: float

    def __post_init__(self):
        centre = np.asarray(self.centre, dtype=np.float64).reshape(-1)
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise ValueError(f'centre must be 3 finite numbers, got {self.centre!r}')
        scale = float(self.scale)
        if not np.isfinite(scale) or scale <= 0.0:
            raise ValueError(f'scale must be a positive finite number of metres, got {scale}')
        object.__setattr__(self, 'centre', centre)
        object.__setattr__(self, 'scale', scale)

    @classmethod
    def for_mesh(cls, vertices, scale):
        """Return the normalisation of a mesh: its vertex mean, the dataset ``scale``."""
        return cls(centre=mesh_centre(vertices), scale=scale)

    def to_model(self, values):
        """
        Map points (..., 3) or poses (..., 6) from metres to normalised space.

        Works on numpy arrays (same dtype out as in, floats) and torch tensors.
        """
        return self._apply(values, forward=True)

    def to_metres(self, values):
        """Map points (..., 3) or poses (..., 6) from normalised space back to metres."""
        return self._apply(values, forward=False)

    def _apply(self, values, forward):
        if values.shape[-1] not in (3, 6):
            raise ValueError(f'expected (..., 3) points or (..., 6) poses, got {values.shape}')
        if hasattr(values, 'detach'):  # torch tensor
            import torch

            centre = torch.as_tensor(self.centre, dtype=values.dtype, device=values.device)
            out = values.clone()
        else:
            values = np.asarray(values)
            dtype = values.dtype if np.issubdtype(values.dtype, np.floating) else np.float64
            centre = self.centre.astype(dtype)
            out = values.astype(dtype, copy=True)
        if forward:
            out[..., :3] = (out[..., :3] - centre) / self.scale
        else:
            out[..., :3] = out[..., :3] * self.scale + centre
        return out
